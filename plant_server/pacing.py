"""Real-time pacing on absolute deadlines, with every miss counted.

next deadline = previous deadline + period (never "now + period", which drifts). The
caller waits for traffic until shortly before the deadline (the wait doubles as the
sleep), then `spin_until_deadline` spins the last stretch on the clock, since sleeping
can overshoot by tens of microseconds. The plant spins only once nothing it still
waits for can come (plant_server/server.py), so the spin never starves a peer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from rig_support.streaming_stats import StreamingQuantiles

DEFAULT_SPIN_S = 200e-6


@dataclass
class PacerStats:
    periods: int = 0
    misses: int = 0  # a step taken later than its deadline by more than the tolerance
    overruns: int = 0  # fell a whole period behind: the schedule was re-anchored
    lateness_ns: StreamingQuantiles = field(default_factory=StreamingQuantiles)  # step time - deadline


class RealtimePacer:
    def __init__(self, period_s: float, miss_tolerance_s: float | None = None, spin_s: float = DEFAULT_SPIN_S) -> None:
        self.period_ns = round(period_s * 1e9)
        self.tolerance_ns = round((period_s / 10 if miss_tolerance_s is None else miss_tolerance_s) * 1e9)
        self.spin_ns = round(spin_s * 1e9)
        self.stats = PacerStats()
        self.deadline_ns = 0

    def start(self, now_ns: int | None = None) -> int:
        self.deadline_ns = (time.monotonic_ns() if now_ns is None else now_ns) + self.period_ns
        return self.deadline_ns

    def wait_budget_s(self) -> float:
        """How long the caller may block waiting for traffic before spinning."""
        return max(0.0, (self.deadline_ns - self.spin_ns - time.monotonic_ns()) / 1e9)

    def spin_until_deadline(self) -> None:
        while time.monotonic_ns() < self.deadline_ns:
            pass

    def mark_step(self) -> int:
        """Call when the step happens; returns its lateness (ns) and advances the deadline."""
        now = time.monotonic_ns()
        late = now - self.deadline_ns
        s = self.stats
        s.periods += 1
        s.lateness_ns.add(late)
        if late > self.tolerance_ns:
            s.misses += 1
        if late > self.period_ns:
            s.overruns += 1
            self.deadline_ns = now + self.period_ns  # do not burst to catch up
        else:
            self.deadline_ns += self.period_ns
        return late
