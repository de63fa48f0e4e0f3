"""`hil bench profile`: where one loop period goes, in both processes, sampled by py-spy.

A lockstep rehearsal at 1 kHz (paper-coupled, classical PD, MAVLink, signed, recording on)
with each process under `py-spy record --idle` (wall-clock samples, waits included, at
`rate_hz`), default scheduling: a sampler competing with SCHED_FIFO processes for two
cores would be starved and sample nothing. Each sample of the loop is put in the first
category whose marker is on its stack, innermost frame first; a category's time per
period is its samples over the rate, over the steps. Sampling does not slow the sampled
process the way cProfile does, so the figures are the loop's own, to sampling error.
py-spy needs to ptrace the processes (root, or CAP_SYS_PTRACE / kernel.yama.ptrace_scope 0).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

from hil.bench.loop import recorder_cpu_us_per_step
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.tables import format_table

# (category, markers): a frame matches when its "function (file)" text starts with a marker.
PLANT_CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("waiting for the autopilot's answer (polling, yielding, select)", ("MavlinkLink._read", "_give_way")),
    ("sendto of the state", ("MavlinkLink._write",)),
    ("recording: wire taps, step record, pipe commit", ("Recorder.",)),
    ("decoding the command (fast path, CRC, signature, sequence, binding)", ("MavlinkCodec.decode_datagram",)),
    ("checking the command (values, echo) and queueing it", ("Link._accept", "MavlinkLink._decode")),
    ("encoding the state (quaternion, pack, CRC, signature)", ("MavlinkCodec.encode",)),
    ("the vehicle's RK4 step", ("Plant.step",)),
    ("heartbeats, announcements, status", ("PlantServer._periodic",)),
    ("Link.send / Link.recv bookkeeping", ("Link.send", "Link.recv")),
    ("the server loop itself (latching, failsafe, step bookkeeping)", ("PlantServer.",)),
)
AUTOPILOT_CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("waiting for the next state (polling, yielding, select)", ("MavlinkLink._read", "_give_way")),
    ("sendto of the command", ("MavlinkLink._write",)),
    ("decoding the state (fast path, CRC, signature, sequence, quaternion)", ("MavlinkCodec.decode_datagram",)),
    ("checking the state and queueing it", ("Link._accept", "MavlinkLink._decode")),
    ("the control law, three channels", ("AttitudeAutopilot.__call__",)),
    ("encoding the command (pack, CRC, signature)", ("MavlinkCodec.encode",)),
    ("heartbeat and counters", ("AutopilotNode._heartbeat",)),
    ("Link.send / Link.recv bookkeeping", ("Link.send", "Link.recv")),
    ("the node loop itself (answer bookkeeping, clipping)", ("AutopilotNode.",)),
)
LOOP_MARKERS = {"plant": ("PlantServer._lockstep_period", "PlantServer._publish", "PlantServer._periodic"),
                "autopilot": ("AutopilotNode.run",)}
NOT_LOOP = ("PlantServer.wait_for_autopilot", "PlantServer._drain", "AutopilotNode.summary")


def _frame_name(frame: str) -> str:
    """'Link.send (protocols/link.py:210)' -> 'Link.send'."""
    return frame.split(" (", 1)[0]


def categorise(raw_lines: list[str], loop_markers: tuple[str, ...],
               categories: tuple[tuple[str, tuple[str, ...]], ...]) -> Counter[str]:
    """Samples per category from py-spy's raw (collapsed-stack) output."""
    counts: Counter[str] = Counter()
    for line in raw_lines:
        stack, _, n = line.rstrip().rpartition(" ")
        if not n.isdigit():
            continue
        frames = [_frame_name(f) for f in stack.split(";")]
        if not any(f in loop_markers for f in frames) or any(f in NOT_LOOP for f in frames):
            continue
        for frame in reversed(frames):
            name = next((c for c, markers in categories if frame.startswith(markers)), None)
            if name is not None:
                counts[name] += int(n)
                break
        else:
            counts["other"] += int(n)
    return counts


def run_profile(sim_seconds: float = 30.0, rate_hz: int = 1000, out_dir: str = "out/bench") -> dict[str, Any]:
    beside = Path(sys.executable).parent / "py-spy"  # the venv's, whatever PATH says
    py_spy = str(beside) if beside.exists() else shutil.which("py-spy")
    if py_spy is None:
        raise RuntimeError("py-spy is not installed: it comes with the [test] extra (make test installs it)")
    with tempfile.TemporaryDirectory(prefix="hil-profile-") as tmp:
        files = {"plant": Path(tmp) / "plant.txt", "autopilot": Path(tmp) / "autopilot.txt"}

        def wrap(name: str) -> tuple[str, ...]:
            return (py_spy, "record", "--idle", "--nonblocking", "--rate", str(rate_hz), "--format", "raw",
                    "--output", str(files[name]), "--")

        res = run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "pd", f"{out_dir}/profile.mcap",
                                      free_udp_port(), duration_s=sim_seconds, quiet=True,
                                      plant_wrapper=wrap("plant"), autopilot_wrapper=wrap("autopilot")))
        if res["plant"] is None or not files["plant"].exists() or not files["autopilot"].exists():
            raise RuntimeError(f"the profiled run did not finish (exit {res['exit_status']}); py-spy needs to "
                               "ptrace its process: root, CAP_SYS_PTRACE or kernel.yama.ptrace_scope=0")
        steps = res["plant"]["steps"]
        per_process = {}
        for name, categories in (("plant", PLANT_CATEGORIES), ("autopilot", AUTOPILOT_CATEGORIES)):
            counts = categorise(files[name].read_text().splitlines(), LOOP_MARKERS[name], categories)
            per_process[name] = {c: n / rate_hz / steps * 1e6 for c, n in counts.most_common()}
    autopilot_wall_s = (res["autopilot"] or {}).get("wall_time_s")
    return {"steps": steps, "rate_hz": rate_hz, "wall_us_per_period": res["plant"]["wall_time_s"] / steps * 1e6,
            # The autopilot's run() starts before the plant's loop and ends after it, so its samples
            # can exceed the plant's period; this is its own bound.
            "autopilot_wall_us_per_period": autopilot_wall_s / steps * 1e6 if autopilot_wall_s else None,
            "plant_cpu_us_per_step": res["plant"]["cpu_us_per_step"],
            "autopilot_cpu_us_per_answer": (res["autopilot"] or {}).get("cpu_us_per_answer"),
            "recorder_cpu_us_per_period": recorder_cpu_us_per_step(res["plant"]),
            "us_per_period": per_process}


def format_profile(p: dict[str, Any]) -> str:
    rows = [[name, category, f"{us:.1f}"] for name, cats in p["us_per_period"].items() for category, us in cats.items()]
    return (f"where one 1 kHz lockstep period goes ({p['steps']} periods, py-spy at {p['rate_hz']} Hz, wall clock, "
            f"default scheduling):\n"
            + format_table(["process", "where", "us per period"], rows)
            + f"\nperiod {p['wall_us_per_period']:.0f} us wall; CPU per period (user + system, this run): "
              f"plant {p['plant_cpu_us_per_step']:.0f} us, autopilot {p['autopilot_cpu_us_per_answer']:.0f} us"
            + ("" if p.get("recorder_cpu_us_per_period") is None else
               f", the recorder process {p['recorder_cpu_us_per_period']:.0f} us (on the cores the two "
               "ends poll on)"))
