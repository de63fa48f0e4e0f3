"""Offline closed loop: plant and autopilot in one process, no transport.

Sampling is that of the real loop: at t_k the autopilot reads the state, and its
command acts from t_k plus the scenario's modelled command delay (default zero: held
over [t_k, t_k+1)), as the lockstep plant applies it (plant_server/command_timing.py).
The same Plant and controller objects serve the two-process rehearsal, so differences
between the two are the link's. A countdown ([run] countdown_s, none by default offline) is
flown as the plant flies it: the vehicle held, every state answered, no answer acting.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
from logs.recorder import McapSink
from logs.run_metadata import run_metadata
from logs.schemas import StepRecord, actuation, step_document, true_state_document
from logs.step_metrics import StepMetrics, step_metrics
from logs.structure_growth import growth_rate_per_s
from logs.topics import STEP_TOPIC, TRUE_STATE_TOPIC
from plant_server.actuator import arrival_period, saturated_channels
from plant_server.command_timing import ModelledTiming, timed
from plant_server.scenario import Scenario
from protocols.link import WireRecord
from protocols.memory import encode_json
from protocols.messages import Guidance, Message, SwingCommand, VehicleState
from rig_support.axes import ANGLE_SLOT, CHANNELS, channel_angles
from rig_support.swing import clip3


@dataclass
class Trajectory:
    """Sampled run: row k is the state at t_k and the command computed from it."""

    t_s: np.ndarray  # (n,)
    state: np.ndarray  # (n, 6): phi, psi, theta, w_x, w_y, w_z (true)
    command: np.ndarray  # (n, 3): delta_theta, delta_psi, delta_phi achieved (after the actuator)
    reference: tuple[float, float, float]  # pitch, yaw, roll
    saturation_counts: dict[str, int]
    commanded: np.ndarray  # (n, 3): what the autopilot asked for, before the actuator
    rate_limited: np.ndarray  # (n, 3) bool: the rate limit acted in period k
    position_limited: np.ndarray  # (n, 3) bool: the position limit acted in period k
    rate_limit_counts: dict[str, int]
    measured: np.ndarray | None = None  # (n, 6): what the autopilot saw (None: the true state)
    # Per period: (offset_s, seq of the state answered) of each command that took effect in it.
    actuations: list[tuple[tuple[float, int], ...]] | None = None

    def angle(self, channel: str) -> np.ndarray:
        return self.state[:, ANGLE_SLOT[channel]]

    def metrics(self) -> dict[str, StepMetrics]:
        """Step metrics on the true attitude (what the vehicle did, not what was measured)."""
        return {
            ch: step_metrics(self.t_s, self.angle(ch), ref)
            for ch, ref in zip(CHANNELS, self.reference)
        }

    def structure_growth(self, rate_hz: float, channels: tuple[str, ...]) -> dict[str, float | None]:
        """Per channel with bending: how fast the bending as sensed grows (logs/structure_growth.py)."""
        if self.measured is None:
            return {}
        return {ch: growth_rate_per_s(self.measured[:, ANGLE_SLOT[ch]], self.state[:, ANGLE_SLOT[ch]], rate_hz)
                for ch in channels}

    def limit_time_s(self) -> dict[str, dict[str, float]]:
        """Time each channel spent in its rate limit and its position limit."""
        dt = float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0
        out = {}
        for i, ch in enumerate(CHANNELS):
            out[ch] = {"rate_limit_s": float(self.rate_limited[:, i].sum()) * dt,
                       "position_limit_s": float(self.position_limited[:, i].sum()) * dt}
        return out


def simulate(scenario: Scenario, config: AutopilotConfig, delay_steps: int = 0) -> Trajectory:
    """Run the scenario for its duration at its control rate.

    `delay_steps` > 0 applies each command that many periods after the state it
    answers (zero command before), to show what a late command does to the loop. It is a
    study's delay, not the actuator's (`[actuator] delay_periods`, which takes the plant off the
    paper's ideal path), but picked by the same rule (`arrival_period`).
    """
    plant = scenario.plant()
    autopilot = AttitudeAutopilot(config, scenario.rate_hz)
    ref = scenario.command.as_tuple()
    n = scenario.steps + 1
    states: list[tuple[float, ...]] = []
    measured: list[tuple[float, ...]] = []
    commands: list[tuple[float, float, float]] = []
    commanded: list[tuple[float, float, float]] = []
    rate_limited: list[list[bool]] = []
    position_limited: list[list[bool]] = []
    dt = plant.period_s
    limit = scenario.swing_limit_rad
    answers: list[tuple[float, float, float]] = []  # by the period whose state each answers
    timing = ModelledTiming(scenario.command_delay, dt) if scenario.command_delay.active else None
    actuations: list[tuple[tuple[float, int], ...]] = []
    s0 = plant.state
    for _ in range(scenario.countdown_periods("offline")):
        # The terminal count ([run] countdown_s): the vehicle held, the autopilot answering on
        # the initial attitude; its answers never act.
        m = plant.measure()
        autopilot(channel_angles(s0), channel_angles(m), dt)
    for k in range(n):
        states.append(plant.state)
        m = plant.measure()
        measured.append(m)
        answers.append(autopilot(ref, channel_angles(m), dt))
        commanded.append(answers[k])  # the answer to state k, whenever it acts
        j = arrival_period(k, delay_steps)
        u = answers[j] if j >= 0 else (0.0, 0.0, 0.0)  # none yet: the servos' start
        if not plant.paper:
            # As the autopilot node does, to the full scale the plant announces: a servo
            # driven by the unclamped command (the PD's 357 rad kick) would not be the rig's. A
            # non-finite one goes on to the plant's guard, which holds the channel and counts it
            # (the node sends nothing, and the plant holds what it has).
            u = clip3(u, limit)
        if k + 1 < n:
            if timing is None:
                plant.step(u)
                actuations.append(((0.0, j),) if j >= 0 else ())
            else:
                timing.answer(k, u)
                due = timing.due(k)
                plant.step_timed(timed(due))
                actuations.append(tuple((a.offset_s, a.state_seq) for a in due))
            commands.append(plant.applied)
            rate, position = plant.limits_active
        else:  # the last sample's answer is never applied: show where it would leave the nozzle
            commands.append(plant.preview(u))
            rate, position = [False] * 3, [False] * 3
        rate_limited.append(rate)
        position_limited.append(position)
    t = np.arange(n) * dt
    return Trajectory(t, np.array(states), np.array(commands), ref, plant.saturation_counts, np.array(commanded),
                      np.array(rate_limited), np.array(position_limited), plant.rate_limit_counts,
                      np.array(measured) if scenario.sensors.enabled or scenario.structure.active else None,
                      actuations)


def record_offline(tr: Trajectory, scenario: Scenario, controller: str, path: Path,
                   autopilot_config: str | None = None) -> Path:
    """Write an offline run in the rig's recording format, so `hil review` reads it like a
    HIL run: states sent and commands received at the same (simulated) instant, i.e. a loop
    with zero latency. log_time is simulated time in ns (see the "clock" metadata). The
    autopilot's configuration file's text, if one was flown, is recorded as a rehearsal's is."""
    period_ns = round(1e9 / scenario.rate_hz)
    sink = McapSink(path, flush_interval_s=0.5)
    sink.handle(("meta", run_metadata(
        "offline-simulator", scenario=scenario, mode="offline", transport="none",
        run={"label.controller": controller,
             **({"label.autopilot_config": autopilot_config} if autopilot_config is not None else {})},
        clock={"log_time": "simulated time in nanoseconds (offline run: no wall clock)"})))

    def wire(direction: str, t_ns: int, message: Message) -> None:
        sink.wire(WireRecord(direction, t_ns, "memory", (encode_json(message),), (message,)))

    wire("tx", 0, Guidance(*tr.reference))
    commanded = tr.commanded
    n = len(tr.t_s)
    sent = tr.state if tr.measured is None else tr.measured
    acting: int | None = None  # the state the command in effect answers (None: none has acted)
    for k in range(n):
        t_ns = k * period_ns
        t_us = round(k * 1e6 / scenario.rate_hz)
        wire("tx", t_ns, VehicleState(k, t_us, *map(float, sent[k]), 0))
        if tr.measured is not None:
            sink.json(TRUE_STATE_TOPIC, t_ns, true_state_document(k, t_us, tr.state[k]))
        c = commanded[k]
        wire("rx", t_ns, SwingCommand(k, t_us, float(c[0]), float(c[1]), float(c[2]), 0, 0))
        if k + 1 < n:
            a = tr.command[k]
            rate = [bool(v) for v in tr.rate_limited[k]]
            position = [bool(v) for v in tr.position_limited[k]]
            acts = tuple(actuation(k, period_ns, round(offset * 1e9), seq) for offset, seq in tr.actuations[k]) \
                if tr.actuations is not None else (actuation(k, period_ns, 0, k),)
            if acts:  # else the command in effect holds, as the plant's does
                acting = acts[-1][1]
            in_effect = (0.0, 0.0, 0.0) if acting is None else tuple(map(float, commanded[acting]))
            channels = saturated_channels(position, [in_effect, *(commanded[seq] for _, seq, _ in acts)],
                                          scenario.swing_limit_rad)
            sink.json(STEP_TOPIC, t_ns, step_document(StepRecord(
                k, t_us, tuple(map(float, a)), in_effect, acting, False, any(channels), rate, position,
                None, acts, channels)))
    sink.finish()
    return path
