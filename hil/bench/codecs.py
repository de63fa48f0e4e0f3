"""Benchmark: encode + decode cost per message of each wire mapping, against a 1 kHz period."""

from __future__ import annotations

import time
from collections.abc import Callable
from itertools import count

from logs.tables import format_table
from protocols.can_codec import CanCodec
from protocols.mavlink_codec import MavlinkCodec
from protocols.memory import decode_json, encode_json
from protocols.messages import Node, SwingCommand, VehicleState

PERIOD_US = 1000.0
Codec = MavlinkCodec | CanCodec


def _time_us(fn: Callable[[], object], n: int) -> float:
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - start) / n)
    return best * 1e6


def _decoder(codec: Codec) -> Callable[[bytes], list]:
    return codec.decode_datagram if isinstance(codec, MavlinkCodec) else codec.decode


def _measure(plant: Codec, autopilot: Codec, n: int) -> tuple[float, float]:
    """(state us, command us): encode at one end plus decode at the other."""
    for c in (plant, autopilot):
        c.swing_full_scale_rad, c.rate_hz = 400.0, 1000.0
    seqs = count(1)
    decode_at_autopilot, decode_at_plant = _decoder(autopilot), _decoder(plant)

    def state() -> VehicleState:
        k = next(seqs)
        return VehicleState(k, k * 1000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0)

    def state_cycle() -> None:
        for raw in plant.encode(state()):
            decode_at_autopilot(raw)

    def command_cycle() -> None:
        s = state()
        plant.encode(s)  # a command must answer a state the plant sent
        for raw in autopilot.encode(SwingCommand(s.seq, s.sim_time_us, 1.0, 2.0, 3.0, 5)):
            decode_at_plant(raw)

    def state_encode_only() -> None:
        plant.encode(state())

    t_state = _time_us(state_cycle, n)
    return t_state, _time_us(command_cycle, n) - _time_us(state_encode_only, n)


def run_codec_benchmark(n: int = 2000) -> str:
    rows = []
    key = bytes(range(32))
    for transport, plant, autopilot in (
        ("mavlink", MavlinkCodec(Node.PLANT, attitude_every=0), MavlinkCodec(Node.AUTOPILOT)),
        ("mavlink signed", MavlinkCodec(Node.PLANT, attitude_every=0, signing_key=key),
         MavlinkCodec(Node.AUTOPILOT, signing_key=key)),
        ("can", CanCodec(Node.PLANT), CanCodec(Node.AUTOPILOT)),
    ):
        t_state, t_cmd = _measure(plant, autopilot, n)
        for name, t in (("state", t_state), ("command", t_cmd), ("loop (both)", t_state + t_cmd)):
            rows.append([transport, name, f"{t:.1f}", f"{100 * t / PERIOD_US:.1f} %"])
    msg = VehicleState(1, 1000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0)
    t_json = _time_us(lambda: decode_json(encode_json(msg)), n)
    rows.append(["memory", "state", f"{t_json:.1f}", f"{100 * t_json / PERIOD_US:.1f} %"])
    table = format_table(["transport", "message", "encode+decode [us]", "of a 1 kHz period"], rows)
    return f"codec cost per message (best of 5 x {n}, this machine):\n{table}\n\n{recorder_commit_figures()}"


def recorder_commit_figures(records: int = 5_000) -> str:
    """What the loop pays per commit to the recorder, with a recorder that keeps up and with
    one slowed to fall behind (HIL_RECORDER_TEST_DELAY_S): the pipe is non-blocking, so a slow
    recorder grows a backlog, never the step time."""
    import os
    import tempfile

    import numpy as np

    from logs.recorder import SLOW_ENV, Recorder

    lines = ["recorder commit per record, one 200-byte event each (the loop's cost):"]
    with tempfile.TemporaryDirectory() as tmp:
        for label, delay in (("recorder keeping up", ""), ("recorder slowed, falling behind", "0.2")):
            old = os.environ.get(SLOW_ENV)
            os.environ[SLOW_ENV] = delay
            try:
                rec = Recorder(os.path.join(tmp, f"r{delay or 0}.mcap"))
            finally:
                os.environ.pop(SLOW_ENV) if old is None else os.environ.__setitem__(SLOW_ENV, old)
            cost = np.empty(records)
            for i in range(records):
                rec.event(i, "bench", detail="b" * 160)
                t0 = time.perf_counter_ns()
                rec.commit()
                cost[i] = time.perf_counter_ns() - t0
            backlog = rec.backlog_bytes
            rec.close()
            p50, p99, worst = np.percentile(cost, (50, 99, 100)) / 1e3
            lines.append(f"  {label:32s} p50 {p50:6.1f} us  p99 {p99:6.1f} us  max {worst:7.1f} us  "
                         f"backlog at the end {backlog / 1e6:.1f} MB, dropped {rec.dropped}")
    return "\n".join(lines)
