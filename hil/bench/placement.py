"""`hil bench placement`: which CPU placement of the rig's processes is best under SCHED_FIFO.

The same 1 kHz realtime rehearsal (hil bench's: paper-nominal, classical PD, MAVLink, recording on) with
default scheduling and with SCHED_FIFO under three placements, each run `runs` times in
turn. Figures, never asserted.
"""

from __future__ import annotations

from typing import Any

from hil.bench.hog import CpuHog
from hil.bench.suite import BENCH_CONTROLLER, BENCH_SCENARIO
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.tables import format_table
from rig_support.process_tuning import RtPlan, rt_permitted

_PLACEMENTS: dict[str, RtPlan | None] = {
    "default scheduling": None,
    "SCHED_FIFO, no pinning": RtPlan(plant_cpu=None, autopilot_cpu=None, recorder_cpu=None),
    "SCHED_FIFO, plant + autopilot CPU 1, recorder CPU 0": RtPlan(plant_cpu=1, autopilot_cpu=1, recorder_cpu=0),
    "SCHED_FIFO, plant CPU 1, autopilot + recorder CPU 0": RtPlan(plant_cpu=1, autopilot_cpu=0, recorder_cpu=0),
    "SCHED_FIFO, plant + recorder CPU 1, autopilot CPU 0": RtPlan(plant_cpu=1, autopilot_cpu=0, recorder_cpu=1),
    "SCHED_FIFO, plant CPU 1, autopilot CPU 0, recorder unpinned": RtPlan(plant_cpu=1, autopilot_cpu=0,
                                                                          recorder_cpu=None),
}
PLACEMENTS = {f"{name} (--rt)" if plan == RtPlan() else name: plan for name, plan in _PLACEMENTS.items()}


def run_placement_benchmark(duration_s: float = 3.0, runs: int = 3, out: str = "out/bench", hog: int = 0) -> str:
    """hog: busy processes beside every run (hil/bench/hog.py)."""
    ok, why = rt_permitted()
    if not ok:
        return f"hil bench placement: {why}"
    rows: dict[str, list[dict[str, Any]]] = {name: [] for name in PLACEMENTS}
    failed = dict.fromkeys(PLACEMENTS, 0)  # no summary, or an exit other than 0 and 4 (degraded: still measured)
    with CpuHog(hog) as load:
        for _ in range(runs):
            for name, plan in PLACEMENTS.items():
                res = run_rehearsal(Rehearsal(BENCH_SCENARIO, "mavlink", "realtime", BENCH_CONTROLLER,
                                              f"{out}/placement.mcap", free_udp_port(), duration_s=duration_s,
                                              quiet=True, rt=plan))
                if res["plant"] is not None and res["exit_status"]["plant"] in (0, 4):
                    rows[name].append(res["plant"])
                else:
                    failed[name] += 1

    def span(values: list[float], fmt: str) -> str:
        return "-" if not values else (fmt.format(min(values)) if min(values) == max(values)
                                       else f"{fmt.format(min(values))}-{fmt.format(max(values))}")

    table = []
    for name, plants in rows.items():
        table.append([name, span([p["latency_p50_us"] for p in plants], "{:.0f}"),
                      span([p["latency_p99_us"] for p in plants], "{:.0f}"),
                      span([100 * (1 - p["deadline_misses"] / p["steps"]) for p in plants], "{:.2f}"),
                      span([p["lateness_p99_us"] for p in plants], "{:.0f}"),
                      span([p.get("recorder_backlog_max_bytes", 0) / 2**10 for p in plants], "{:.0f}"),
                      str(len(plants)), str(failed[name])])
    return (f"1 kHz realtime, {BENCH_SCENARIO}, {BENCH_CONTROLLER}, MAVLink, recording on, {load.describe()}; "
            f"{duration_s:g} s x {runs} runs each:\n"
            + format_table(["placement", "latency p50 [us]", "p99 [us]", "on time [%]", "lateness p99 [us]",
                            "recorder backlog max [KiB]", "runs", "failed"], table))
