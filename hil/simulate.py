"""Offline closed loop: plant and autopilot in one process, no transport delay.

Sampling is that of the real loop: at t_k the autopilot reads the state, its
command is held over [t_k, t_k+1). The same Plant and controller objects serve
the two-process rehearsal, so differences between the two are the link's.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
from logs.step_metrics import StepMetrics, step_metrics
from plant_server.plant import Plant
from plant_server.scenario import Scenario

CHANNEL_NAMES = ("pitch", "yaw", "roll")


@dataclass
class Trajectory:
    """Sampled run: row k is the state at t_k and the command computed from it."""

    t_s: np.ndarray  # (n,)
    state: np.ndarray  # (n, 6): phi, psi, theta, w_x, w_y, w_z
    command: np.ndarray  # (n, 3): delta_theta, delta_psi, delta_phi as applied (saturated)
    reference: tuple[float, float, float]  # pitch, yaw, roll
    saturation_counts: dict[str, int]
    commanded: np.ndarray | None = None  # (n, 3): what the autopilot asked for, before saturation

    def angle(self, channel: str) -> np.ndarray:
        return self.state[:, {"pitch": 2, "yaw": 1, "roll": 0}[channel]]

    def metrics(self) -> dict[str, StepMetrics]:
        return {
            ch: step_metrics(self.t_s, self.angle(ch), ref)
            for ch, ref in zip(CHANNEL_NAMES, self.reference)
        }


def simulate(scenario: Scenario, config: AutopilotConfig, delay_steps: int = 0) -> Trajectory:
    """Run the scenario for its duration at its control rate.

    `delay_steps` > 0 applies each command that many periods after the state it
    answers (zero command before), to show what a late command does to the loop.
    """
    plant = Plant(scenario.model, scenario.rate_hz, scenario.swing_limit_rad, scenario.physics_substeps)
    autopilot = AttitudeAutopilot(config)
    ref = scenario.command.as_tuple()
    n = scenario.steps + 1
    states: list[tuple[float, ...]] = []
    commands: list[tuple[float, float, float]] = []
    commanded: list[tuple[float, float, float]] = []
    dt = plant.period_s
    pending: deque[tuple[float, float, float]] = deque([(0.0, 0.0, 0.0)] * delay_steps)
    for k in range(n):
        s = plant.state
        states.append(s)
        pending.append(autopilot(ref, (s[2], s[1], s[0]), dt))
        u = pending.popleft()
        commanded.append(u)
        if k + 1 < n:
            plant.step(u)
            commands.append(plant.applied)
        else:
            commands.append(plant.limiter(u))
    t = np.arange(n) * dt
    return Trajectory(t, np.array(states), np.array(commands), ref, dict(plant.limiter.saturation_counts),
                      np.array(commanded))


def record_offline(tr: Trajectory, scenario: Scenario, controller: str, path: Path) -> Path:
    """Write an offline run in the rig's recording format, so `hil review` reads it like a
    HIL run: states sent and commands received at the same (simulated) instant, i.e. a loop
    with zero latency. log_time is simulated time in ns (see the "clock" metadata)."""
    import json

    from logs.recorder import McapSink
    from plant_server.versions import versions
    from protocols.link import WireRecord
    from protocols.memory import encode_json
    from protocols.messages import Guidance, Message, SwingCommand, VehicleState

    period_ns = round(1e9 / scenario.rate_hz)
    sink = McapSink(path, flush_interval_s=0.5)
    sink.handle(("meta", {
        "clock": {"log_time": "simulated time in nanoseconds (offline run: no wall clock)"},
        "scenario": {"json": json.dumps(scenario.to_dict()), "name": scenario.name, "source": scenario.source},
        "run": {"role": "offline-simulator", "mode": "offline", "transport": "none",
                "rate_hz": str(scenario.rate_hz), "duration_s": str(scenario.duration_s),
                "label.controller": controller},
        "versions": versions(),
    }))

    def wire(direction: str, t_ns: int, message: Message) -> None:
        sink.wire(WireRecord(direction, t_ns, "memory", (encode_json(message),), (message,)))

    wire("tx", 0, Guidance(*tr.reference))
    commanded = tr.command if tr.commanded is None else tr.commanded
    n = len(tr.t_s)
    for k in range(n):
        t_ns = k * period_ns
        t_us = round(k * 1e6 / scenario.rate_hz)
        x = tr.state[k]
        wire("tx", t_ns, VehicleState(k, t_us, *map(float, x), 0))
        c = commanded[k]
        wire("rx", t_ns, SwingCommand(k, t_us, float(c[0]), float(c[1]), float(c[2]), 0, 0))
        if k + 1 < n:
            a = tr.command[k]
            sink.json("/plant/step", t_ns, {"seq": k, "sim_time_us": t_us, "applied_rad": [float(v) for v in a],
                                            "command_seq": k, "failsafe": False,
                                            "saturated": bool(np.any(np.abs(a) >= scenario.swing_limit_rad)),
                                            "late_ns": None})
    sink.finish()
    return path
