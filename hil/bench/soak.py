"""`hil bench soak`: a long realtime rehearsal, watching every process's memory.

The rehearsal runs in a thread; the main thread samples the resident set (VmRSS) of every
process below this one every `sample_s`, by role (plant, autopilot, recorder). Each role's
slope is a least-squares line through its samples after the warm-up (the first two minutes:
imports, first allocations, the MCAP writer's first chunks). Figures, never asserted.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.bench.hog import CpuHog
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.tables import format_table
from rig_support.process_tuning import RtPlan, rt_permitted

SOAK_SCENARIO = "paper-coupled"
SOAK_CONTROLLER = "pd"
WARMUP_S = 120.0
TARGET_KIB_PER_MIN = 64.0
# Roles by the module a process runs (python -m MODULE); anything else below us is "other".
_ROLES = {"plant_server.cli": "plant", "autopilot.cli": "autopilot", "logs.recorder": "recorder"}


def _children() -> dict[int, int]:
    """pid -> ppid for every process on the machine (from /proc)."""
    parents = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                stat = Path(entry.path, "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    return parents


def _descendants(root: int) -> list[int]:
    parents = _children()
    out, frontier = [], [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out += kids
        frontier += kids
    return out


def _role(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    for i, arg in enumerate(argv[:-1]):
        if arg == b"-m":
            return _ROLES.get(argv[i + 1].decode(), argv[i + 1].decode())
    return None


def _rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


@dataclass
class MemoryTrace:
    samples: dict[str, list[tuple[float, int]]] = field(default_factory=dict)  # role -> (t_s, KiB)

    def sample(self, t_s: float) -> None:
        for pid in _descendants(os.getpid()):
            role, rss = _role(pid), _rss_kib(pid)
            if role is not None and rss is not None:
                self.samples.setdefault(role, []).append((t_s, rss))

    def slopes(self, warmup_s: float = WARMUP_S) -> dict[str, dict[str, Any]]:
        out = {}
        for role, pts in self.samples.items():
            after = [(t, kib) for t, kib in pts if t >= warmup_s]
            row: dict[str, Any] = {"first_kib": pts[0][1], "last_kib": pts[-1][1], "samples": len(after)}
            if len(after) >= 3:
                t, kib = np.array(after, dtype=float).T
                row["slope_kib_per_min"] = float(np.polyfit(t / 60.0, kib, 1)[0])
            out[role] = row
        return out


def run_soak(minutes: float = 20.0, sample_s: float = 10.0, rt: bool = True, out: str = "out/bench/soak.mcap",
             scenario: str = SOAK_SCENARIO, controller: str = SOAK_CONTROLLER, hog: int = 0) -> dict[str, Any]:
    """hog: busy processes beside the run (a loaded machine); they are not sampled."""
    plan = RtPlan() if rt and rt_permitted()[0] else None
    duration_s = minutes * 60.0
    r = Rehearsal(scenario, "mavlink", "realtime", controller, out, free_udp_port(), duration_s=duration_s,
                  quiet=True, rt=plan)
    result: dict[str, Any] = {}

    def fly() -> None:
        try:
            result["run"] = run_rehearsal(r)
        except Exception as exc:  # reported below, not lost in the thread
            result["error"] = f"{type(exc).__name__}: {exc}"

    trace = MemoryTrace()
    flight = threading.Thread(target=fly, daemon=True)
    with CpuHog(hog) as load:
        t0 = time.monotonic()
        flight.start()
        while flight.is_alive():
            trace.sample(time.monotonic() - t0)
            flight.join(sample_s)
    return {"minutes": minutes, "rt": plan is not None, "scenario": scenario, "controller": controller,
            "load": load.describe(), "hog": hog,
            "memory": trace.slopes(min(WARMUP_S, duration_s / 3)), "recording": out,
            "recording_bytes": Path(out).stat().st_size if Path(out).exists() else None, **result}


def format_soak(s: dict[str, Any]) -> str:
    if "error" in s:
        return f"hil bench soak: the rehearsal failed: {s['error']}"
    rows = []
    for role, m in sorted(s["memory"].items()):
        slope = m.get("slope_kib_per_min")
        verdict = "-" if slope is None else ("met" if slope < TARGET_KIB_PER_MIN else "MISSED")
        rows.append([role, f"{m['first_kib'] / 1024:.1f}", f"{m['last_kib'] / 1024:.1f}",
                     "-" if slope is None else f"{slope:+.1f}", verdict])
    rate = (s.get("run") or {}).get("plant", {}) or {}
    rate_hz = rate.get("steps", 0) / rate["sim_time_s"] if rate.get("sim_time_s") else None
    lines = [f"soak: {s['minutes']:g} min realtime, {s['scenario']}, {s['controller']}, MAVLink, "
             f"{'-' if rate_hz is None else f'{rate_hz:g} Hz'}, recording on, "
             f"--rt {'on' if s['rt'] else 'off'}, {s.get('load', 'idle machine')}",
             format_table(["process", "RSS first [MiB]", "RSS last [MiB]", "slope after warm-up [KiB/min]",
                           f"< {TARGET_KIB_PER_MIN:g} KiB/min"], rows)]
    run = s.get("run") or {}
    plant = run.get("plant")
    if plant:
        hours = plant["sim_time_s"] / 3600 if plant["steps"] else 0.0

        def per_h(n: int) -> str:
            return f"{n / hours:.0f}/h"

        lines.append(f"latency p50/p99/max {plant['latency_p50_us']:.0f}/{plant['latency_p99_us']:.0f}/"
                     f"{plant['latency_max_us']:.0f} us; deadline misses {plant['deadline_misses']} "
                     f"({per_h(plant['deadline_misses'])}); late commands {plant['late_commands']} "
                     f"({per_h(plant['late_commands'])}); failsafe steps {plant['failsafe_steps']} "
                     f"({plant['failsafe_steps'] / plant['steps'] * 3600:.2f} s/h)"
                     if hours else "no steps flown")
    if s.get("recording_bytes"):
        mib_per_h = s["recording_bytes"] / 2**20 / (s["minutes"] / 60)
        lines.append(f"recording {s['recording']}: {s['recording_bytes'] / 2**20:.0f} MiB, "
                     f"{mib_per_h:.0f} MiB per hour (24 h: {mib_per_h * 24 / 1024:.1f} GiB)")
    if plant:
        backlog_mib = plant.get("recorder_backlog_max_bytes", 0) / 2**20
        lines.append(f"recorder backlog held by the plant: at most {backlog_mib:.2f} MiB; flown behind its clock "
                     f"in {plant.get('behind_windows', 0)} of {plant.get('status_windows', 0)} one-second windows")
    for w in run.get("warnings", []):
        lines.append(f"warning: {w}")
    for f in (plant or {}).get("flags", []):
        lines.append(f"flag: {f}")
    return "\n".join(lines)
