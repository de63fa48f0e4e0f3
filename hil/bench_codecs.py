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
    for transport, plant, autopilot in (
        ("mavlink", MavlinkCodec(Node.PLANT, attitude_every=0), MavlinkCodec(Node.AUTOPILOT)),
        ("can", CanCodec(Node.PLANT), CanCodec(Node.AUTOPILOT)),
    ):
        t_state, t_cmd = _measure(plant, autopilot, n)
        for name, t in (("state", t_state), ("command", t_cmd), ("loop (both)", t_state + t_cmd)):
            rows.append([transport, name, f"{t:.1f}", f"{100 * t / PERIOD_US:.1f} %"])
    msg = VehicleState(1, 1000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0)
    t_json = _time_us(lambda: decode_json(encode_json(msg)), n)
    rows.append(["memory", "state", f"{t_json:.1f}", f"{100 * t_json / PERIOD_US:.1f} %"])
    table = format_table(["transport", "message", "encode+decode [us]", "of a 1 kHz period"], rows)
    return f"codec cost per message (best of 5 x {n}, this machine):\n{table}"
