"""How often this machine itself takes the CPU away from a real-time thread.

A thread at the plant's priority on the plant's CPU reads the clock in a tight loop and
notes every gap between two reads (an interrupt, the hypervisor running something else,
a kernel thread). A loop stepping on 1 kHz deadlines is late by more than its tolerance
at every deadline that falls more than the tolerance before the end of a gap, so the gaps
give the share of periods no loop on this machine can have on time: the ceiling the
on-time figures are to be read against. It spins in bursts of at most 0.5 s, so the
kernel's real-time throttling (95 % of each second) never cuts in.

Run as `python -m hil.bench.machine_noise CPU PRIORITY SECONDS` (prints JSON), or through
`measure()`, which runs that in a process of its own.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

GAP_NS = 10_000  # gaps shorter than this are the loop itself
BURST_S = 0.5


def gaps_ns(seconds: float) -> tuple[list[int], float]:
    """Every gap longer than GAP_NS while spinning for `seconds` in total, and the time spun."""
    gaps: list[int] = []
    spun_ns = 0
    clock = time.monotonic_ns
    while spun_ns < seconds * 1e9:
        start = prev = clock()
        end = start + round(min(BURST_S, seconds - spun_ns / 1e9) * 1e9)
        while prev < end:
            now = clock()
            if now - prev > GAP_NS:
                gaps.append(now - prev)
            prev = now
        spun_ns += prev - start
        time.sleep(0.05)  # off the CPU between bursts: real-time throttling never applies
    return gaps, spun_ns / 1e9


def summarise(gaps: list[int], seconds: float, period_s: float = 1e-3, tolerance_s: float = 1e-4) -> dict[str, Any]:
    tol_ns, period_ns = tolerance_s * 1e9, period_s * 1e9
    late_periods = sum(max(0.0, g - tol_ns) for g in gaps) / period_ns
    return {
        "seconds": seconds,
        "gaps_over_100us_per_s": sum(g > 100_000 for g in gaps) / seconds,
        "gaps_over_1ms_per_s": sum(g > 1_000_000 for g in gaps) / seconds,
        "longest_gap_us": max(gaps, default=0) / 1e3,
        "lost_share": sum(gaps) / (seconds * 1e9),
        # Share of deadlines (period_s apart) that fall more than tolerance_s before a gap ends.
        "late_share": late_periods / (seconds / period_s),
        "period_s": period_s,
        "tolerance_s": tolerance_s,
    }


def measure(cpu: int | None, priority: int | None, seconds: float = 3.0) -> dict[str, Any] | None:
    """The machine's noise on `cpu` at SCHED_FIFO `priority` (None: as this process runs)."""
    argv = [sys.executable, "-m", "hil.bench.machine_noise", str(-1 if cpu is None else cpu), str(priority or 0),
            str(seconds)]
    try:
        out = subprocess.run(argv, capture_output=True, text=True, timeout=seconds * 4 + 30, check=True).stdout
        return json.loads(out)
    except (subprocess.SubprocessError, json.JSONDecodeError, OSError):
        return None


def main() -> int:
    cpu, priority, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
    from rig_support.process_tuning import tune_process

    notes = tune_process(priority or None, None if cpu < 0 else cpu, True)
    gaps, spun = gaps_ns(seconds)
    print(json.dumps({**summarise(gaps, spun), "cpu": None if cpu < 0 else cpu, "priority": priority or None,
                      "settings": notes, "pid": os.getpid()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
