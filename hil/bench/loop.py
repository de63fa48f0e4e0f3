"""Benchmark of the two-process loop at 1 kHz over MAVLink on loopback, against its floor."""

from __future__ import annotations

from typing import Any

from hil.bench.udp_pingpong import pingpong
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.percentiles import percentiles_us
from logs.tables import format_table

# Lockstep with neither end polling its link before it blocks (docs/rehearsal.md), for comparison.
NO_POLLING = ("--spin-us", "0")


def _run(mode: str, record: bool, duration_s: float, rate_hz: float, out: str, poll: bool = True) -> dict[str, Any]:
    extra = () if poll else NO_POLLING
    res = run_rehearsal(Rehearsal("paper-coupled", "mavlink", mode, "fuzzy", out, free_udp_port(),
                                  duration_s=duration_s, rate_hz=rate_hz, quiet=True, record=record,
                                  plant_args=extra, autopilot_args=extra))
    if res["exit_status"]["plant"] != 0 or res["plant"] is None:
        raise RuntimeError(f"{mode} run failed: {res['exit_status']}")
    return res["plant"]


def run_loop_benchmark(duration_s: float = 5.0, rate_hz: float = 1000.0, out_dir: str = "out/bench") -> dict:
    floor_ns = pingpong(count=int(duration_s * rate_hz), rate_hz=rate_hz)
    runs = {
        "realtime, recording": _run("realtime", True, duration_s, rate_hz, f"{out_dir}/realtime.mcap"),
        "realtime, no recording": _run("realtime", False, duration_s, rate_hz, f"{out_dir}/unused.mcap"),
        "lockstep, recording": _run("lockstep", True, duration_s, rate_hz, f"{out_dir}/lockstep.mcap"),
        "lockstep, no recording": _run("lockstep", False, duration_s, rate_hz, f"{out_dir}/unused.mcap"),
        "lockstep, recording, blocking at once": _run("lockstep", True, duration_s, rate_hz,
                                                      f"{out_dir}/unused.mcap", poll=False),
        "lockstep, no recording, blocking at once": _run("lockstep", False, duration_s, rate_hz,
                                                         f"{out_dir}/unused.mcap", poll=False),
    }
    floor_p50, floor_p99, floor_max = percentiles_us(floor_ns, (50, 99, 100))
    rt = runs["realtime, recording"]
    ls, ls_bare = runs["lockstep, recording"], runs["lockstep, no recording"]
    step_cost = ls["wall_time_s"] / ls["steps"]
    bare_cost = ls_bare["wall_time_s"] / ls_bare["steps"]
    return {
        "rate_hz": rate_hz,
        "floor_rtt_us": {"p50": floor_p50, "p99": floor_p99, "max": floor_max},
        "runs": runs,
        "latency_over_floor": rt["latency_p50_us"] / floor_p50,
        "deadline_miss_rate": rt["deadline_misses"] / max(1, rt["steps"]),
        "lockstep_realtime_factor": ls["realtime_factor"],
        "lockstep_polling_gain": ls["realtime_factor"]
        / runs["lockstep, recording, blocking at once"]["realtime_factor"],
        "recording_cost_of_lockstep_step": (step_cost - bare_cost) / bare_cost,
        "recording_latency_delta_us": rt["latency_p50_us"] - runs["realtime, no recording"]["latency_p50_us"],
        # What the recorder process itself burns a lockstep step, on the cores both ends poll on.
        "recorder_cpu_us_per_lockstep_step": recorder_cpu_us_per_step(ls),
    }


def recorder_cpu_us_per_step(plant_summary: dict[str, Any]) -> float | None:
    """The recorder process's CPU a step of a run, from the plant's summary (None: not recorded)."""
    cpu_s = (plant_summary.get("recording") or {}).get("recorder_cpu_s")
    steps = plant_summary.get("steps")
    return None if cpu_s is None or not steps else cpu_s / steps * 1e6


def format_loop_benchmark(b: dict) -> str:
    def f(v: float | None, unit: str = "") -> str:
        return "-" if v is None else f"{v:.0f}{unit}"

    rows = [["raw UDP ping-pong (floor)", f(b["floor_rtt_us"]["p50"]), f(b["floor_rtt_us"]["p99"]),
             f(b["floor_rtt_us"]["max"]), "-", "-", "-"]]
    for name, r in b["runs"].items():
        rows.append([name, f(r["latency_p50_us"]), f(r["latency_p99_us"]), f(r["latency_max_us"]),
                     f(r["lateness_p99_us"]), str(r["deadline_misses"]) if r["mode"] == "realtime" else "-",
                     f"{r['realtime_factor']:.1f}x"])
    table = format_table(["run (1 kHz, MAVLink/UDP loopback)", "p50 [us]", "p99 [us]", "max [us]",
                          "lateness p99 [us]", "misses", "speed"], rows)
    return "\n".join([
        "default scheduling, fuzzy PD on paper-coupled (the real-time targets are for --rt: `hil bench`)",
        table,
        f"latency p50 / floor p50: {b['latency_over_floor']:.2f}",
        f"deadline-miss rate (realtime, recording): {100 * b['deadline_miss_rate']:.2f} %",
        f"lockstep speed: {b['lockstep_realtime_factor']:.1f}x real time "
        f"({b['lockstep_polling_gain']:.1f}x what it is with both ends blocking at once, --spin-us 0)",
        f"recording cost: {100 * b['recording_cost_of_lockstep_step']:.1f} % of a lockstep step, "
        f"{b['recording_latency_delta_us']:+.0f} us on realtime latency p50"
        + ("" if b.get("recorder_cpu_us_per_lockstep_step") is None else
           f"; the recorder process's CPU {b['recorder_cpu_us_per_lockstep_step']:.0f} us a lockstep step"),
    ])
