"""Benchmark: `hil review` on a long 1 kHz recording against the mcap library's own iteration.

The recording is generated in the rig's format (raw units and decoded JSON of states and
commands, plant steps), then each measurement runs in a fresh process so its peak memory
(ru_maxrss) is its own.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from logs.recorder import McapSink
from logs.run_metadata import run_metadata
from logs.schemas import StepRecord, step_document
from logs.topics import STEP_TOPIC
from protocols.link import WireRecord
from protocols.mavlink_codec import MavlinkCodec
from protocols.messages import Guidance, Node, SwingCommand, VehicleState

# The library's fastest way through every message (its seeking reader is slower, and in
# file order holds every decompressed chunk at once).
_FLOOR = """
import resource, sys, time
from mcap.records import Message
from mcap.stream_reader import StreamReader
t = time.perf_counter(); n = 0
with open(sys.argv[1], "rb") as f:
    for record in StreamReader(f).records:
        if isinstance(record, Message):
            n += 1
print(n, time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""
_REVIEW = """
import resource, sys, time
from logs.loop_metrics import run_results
from logs.recording import read_recording
t = time.perf_counter()
doc = run_results(read_recording(sys.argv[1]))
print(doc["loop"]["states_sent"], time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def generate(path: Path, minutes: float, rate_hz: float = 1000.0) -> int:
    """Write a recording of `minutes` at `rate_hz`; returns the number of messages."""
    n = int(minutes * 60 * rate_hz)
    plant, ap = MavlinkCodec(Node.PLANT, attitude_every=0), MavlinkCodec(Node.AUTOPILOT)
    for c in (plant, ap):
        c.swing_full_scale_rad, c.rate_hz = 400.0, rate_hz
    sink = McapSink(path, 1.0)
    scenario = {"name": "bench", "command": {"pitch_rad": 1.0, "yaw_rad": 0.0, "roll_rad": 0.0},
                "actuator": {"swing_limit_rad": 400.0}, "run": {"rate_hz": rate_hz, "duration_s": n / rate_hz}}
    sink.handle(("meta", run_metadata("plant-server", scenario=scenario, mode="realtime", transport="mavlink",
                                      run={"label.controller": "pd"}, with_versions=False)))
    sink.wire(WireRecord("tx", 0, "mavlink", (b"",), (Guidance(1.0, 0.0, 0.0),)))
    period_ns = round(1e9 / rate_hz)
    no_limits = (False, False, False)
    for k in range(n):
        t = 10**9 + k * period_ns
        theta = 1.0 - 0.9 ** (k / 100)
        state = VehicleState(k, k * 1000, 0.0, 0.0, theta, 0.0, 0.0, 0.01)
        cmd = SwingCommand(k, k * 1000, 0.85, 0.0, 0.0, 4, 0)
        sink.wire(WireRecord("tx", t, "mavlink", tuple(plant.encode(state)), (state,)))
        sink.wire(WireRecord("rx", t + 150_000, "mavlink", tuple(ap.encode(cmd)), (cmd,)))
        acts = ((150_000, k, 150_000),)
        record = StepRecord(k, k * 1000, (0.85, 0.0, 0.0), (0.85, 0.0, 0.0), k, False, False, no_limits, no_limits,
                            1000, acts, no_limits)
        sink.json(STEP_TOPIC, t + 900_000, step_document(record))
    sink.finish()
    return sink.messages


def _measure(code: str, path: Path) -> tuple[int, float, int]:
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True,
                         timeout=7200).stdout.split()
    return int(out[0]), float(out[1]), int(out[2])


def run_review_benchmark(minutes: float = 60.0, path: str = "out/bench/review-bench.mcap") -> str:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    messages = generate(p, minutes)
    gen_s = time.perf_counter() - start
    _, t_floor, rss_floor = _measure(_FLOOR, p)
    n_states, t_review, rss_review = _measure(_REVIEW, p)
    mib = 1024.0
    ratio = t_review / t_floor
    return "\n".join([
        f"recording: {minutes:g} min at 1 kHz, {messages} messages, {p.stat().st_size / 2**20:.0f} MiB "
        f"(generated in {gen_s:.0f} s)",
        f"mcap library (StreamReader) iterating every message: {t_floor:.1f} s, peak RSS {rss_floor / mib:.0f} MiB",
        f"hil review (read + metrics, {n_states} states): {t_review:.1f} s, peak RSS {rss_review / mib:.0f} MiB",
        f"review / floor: {ratio:.2f} (target <= 1.5)",
        f"review memory beyond the floor: {(rss_review - rss_floor) / mib:.0f} MiB for {n_states} samples "
        f"(the arrays it keeps: ~{n_states * 8 * 26 / 2**20:.0f} MiB)",
    ])
