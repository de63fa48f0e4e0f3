"""Which reference applies to a state: the guidance received, by the time each applies from.

The plant sends the flight's step ahead of T-0 (Guidance.from_time_us) while the countdown's
reference is still in effect, so the step takes effect at one exact state whatever arrives
when. A state is answered on the guidance with the latest `from_time_us` at or before its
`sim_time_us`; guidance older than that can never apply again and is dropped.
"""

from __future__ import annotations

from protocols.messages import Guidance

# A plant sends at most two at a time (the countdown's and the flight's); more are kept
# only up to this many, the earliest-applying first to go.
MAX_PENDING = 8


class GuidanceSchedule:
    def __init__(self) -> None:
        self._by_from: list[Guidance] = []  # ascending from_time_us, one per from_time_us

    def add(self, guidance: Guidance) -> None:
        """A guidance received; it replaces one that applies from the same time."""
        kept = [g for g in self._by_from if g.from_time_us != guidance.from_time_us]
        kept.append(guidance)
        kept.sort(key=lambda g: g.from_time_us)
        self._by_from = kept[-MAX_PENDING:]

    def reference_at(self, sim_time_us: int) -> tuple[float, float, float] | None:
        """The reference for a state at `sim_time_us` (None: no guidance applies yet)."""
        current = None
        for i, g in enumerate(self._by_from):
            if g.from_time_us > sim_time_us:
                break
            current = i
        if current is None:
            return None
        if current:
            del self._by_from[:current]  # states only move forward: these cannot apply again
        return self._by_from[0].as_tuple()

    def clear(self) -> None:
        self._by_from = []

    def __bool__(self) -> bool:
        return bool(self._by_from)
