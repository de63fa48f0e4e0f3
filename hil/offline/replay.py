"""Re-fly a recorded run offline with each command acting when the recording says it did.

The check that the realtime plant did what it says: the scenario and the controller (and its
configuration, when the rehearsal recorded one) come from the recording's metadata; the
autopilot is re-run on the states it answered, in the order and with the time steps it saw;
each of its commands takes effect in the period and at the offset the plant recorded, failsafe
commands included. It sees the angles as the wire carried them (wrapped past a half turn). The
replayed trajectory must equal the recorded one to the precision of the wire (float32 on
MAVLink and CAN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
from autopilot.config import autopilot_config_from_text
from autopilot.parameters import ParameterError, ParameterSet
from logs.recording import RunData
from logs.step_metrics import StepMetrics, step_metrics
from plant_server.failsafe import Failsafe
from plant_server.scenario import Scenario, scenario_from_dict
from protocols.validate import angles_as_carried
from rig_support.axes import ANGLE_SLOT, CHANNELS, PHI, PSI, THETA, W_X, channel_angles
from rig_support.swing import clip3

ANGLE_INDEX = {"phi_rad": PHI, "psi_rad": PSI, "theta_rad": THETA}  # a record's field: its state slot


# The replay re-flies float64 numbers where the wire carried less. MAVLink's float32: 1e-5 rad
# leaves room for that rounding fed around the loop, far below what a command acting at the
# wrong offset does (0.6 ms at 1 kHz moves the pitch's peak by 4e-3 rad). CAN's DBC steps
# (2^-17 rad of attitude, 2^-10 rad of deflection) are not replayed: 1e-3 rad, measured 1.4e-5
# on a 1 s paper-nominal run over python-can's virtual bus, so on CAN the check is coarser.
# The in-memory link carries floats exactly.
REPLAY_TOLERANCE_RAD = {"mavlink": 1e-5, "can": 1e-3, "memory": 1e-9, "none": 1e-9}


def replay_tolerance_rad(transport: str | None) -> float:
    """How close the replay must come over `transport`; None (a recording that does not say) or
    one unknown here: MAVLink's, the looser of the float links'."""
    return REPLAY_TOLERANCE_RAD.get(transport, REPLAY_TOLERANCE_RAD["mavlink"])


class ReplayError(ValueError):
    """The recording lacks what a replay needs (said in one line)."""


@dataclass
class Replay:
    t_s: np.ndarray
    state: np.ndarray  # (n, 6) true state at each sample, replayed
    recorded: np.ndarray  # (n, 3) phi, psi, theta as recorded (true where a sensor model ran)
    metrics: dict[str, StepMetrics]
    recorded_metrics: dict[str, StepMetrics]
    controller: str
    config_source: str
    tolerance_rad: float  # the recording's wire's (replay_tolerance_rad)

    @property
    def max_angle_error_rad(self) -> float:
        return float(np.max(np.abs(self.state[:, :3] - self.recorded))) if len(self.t_s) else 0.0

    @property
    def agrees(self) -> bool:
        """The plant did what its records say: re-flown and recorded within the wire's rounding."""
        return self.max_angle_error_rad <= self.tolerance_rad

    def as_dict(self) -> dict[str, Any]:
        return {"controller": self.controller, "config": self.config_source, "samples": len(self.t_s),
                "max_angle_error_rad": self.max_angle_error_rad, "tolerance_rad": self.tolerance_rad,
                "agrees": self.agrees, "metrics": self.metrics, "recorded_metrics": self.recorded_metrics}


def recorded_setup(run: RunData) -> tuple[Scenario, AutopilotConfig, str, str]:
    """(scenario, controller configuration, controller name, "defaults" or "recorded") of a run,
    from its recording's metadata alone."""
    scenario_doc = run.scenario
    if scenario_doc is None:
        raise ReplayError("the recording has no scenario metadata: nothing to re-fly")
    scenario = scenario_from_dict(scenario_doc, source=f"{run.path} (recorded scenario)")
    controller = run.run.get("label.controller", "pd")
    text = run.run.get("label.autopilot_config")
    config = AutopilotConfig(controller) if text is None else autopilot_config_from_text(
        text, controller, f"{run.path} (recorded autopilot config)")
    return scenario, config, controller, "defaults" if text is None else "recorded"


def parameter_changes(run: RunData) -> dict[int, list[tuple[str, float]]]:
    """A ground station's changes the recording holds: (name, value) by the state (from T-0) they
    acted from (the plant's `parameter_set` events)."""
    out: dict[int, list[tuple[str, float]]] = {}
    for e in run.events:
        if e.get("kind") == "parameter_set" and e.get("seq") is not None:
            out.setdefault(int(e["seq"]), []).append((str(e["name"]), float(e["new"])))
    return out


class _Retuner:
    """The recorded parameter changes applied to the re-flown autopilot at their states."""

    def __init__(self, run: RunData, config: AutopilotConfig, rate_hz: float) -> None:
        self.changes = parameter_changes(run)
        self.rate_hz = rate_hz
        self.parameters = ParameterSet(config) if self.changes else None

    def at(self, seq: int, autopilot: AttitudeAutopilot) -> None:
        if self.parameters is None or seq not in self.changes:
            return
        try:
            for name, value in self.changes[seq]:
                config = self.parameters.set(name, value, self.rate_hz)
        except ParameterError as exc:
            raise ReplayError(f"the recorded parameter change at state {seq} cannot be re-applied: {exc}") from None
        autopilot.retune(config)


def replay(run: RunData) -> Replay:
    st, acts = run.steps, run.actuations
    scenario, config, controller, config_source = recorded_setup(run)
    if not len(st.get("seq", ())) or not len(acts.get("step_seq", ())):
        raise ReplayError("the recording has no actuation records (made before command timing was recorded)")
    plant = scenario.plant()
    autopilot = AttitudeAutopilot(config, scenario.rate_hz)
    retune = _Retuner(run, config, scenario.rate_hz)
    ref = scenario.command.as_tuple()
    limit = scenario.swing_limit_rad
    try:  # what the plant applied in its failsafe periods, by its own policy object
        failsafe = Failsafe(run.run.get("failsafe", "hold"))
    except ValueError as exc:
        raise ReplayError(f"the recording's failsafe: {exc}") from None

    answered = np.unique(run.commands["state_seq"]) if len(run.commands.get("state_seq", ())) else np.empty(0, int)
    answered_set = set(answered.tolist())
    by_step: dict[int, list[tuple[float, int]]] = {}
    for k, offset, seq in zip(acts["step_seq"].tolist(), acts["offset_ns"].tolist(), acts["command_seq"].tolist()):
        by_step.setdefault(k, []).append((offset / 1e9, seq))
    n_steps = int(st["seq"].max()) + 1
    computed: dict[int, tuple[float, float, float]] = {}
    previous_time_s: float | None = None
    states = []
    period = plant.period_s
    cd = run.countdown
    if cd is not None:
        # The terminal count as the autopilot flew it: on the initial attitude, the vehicle
        # held; its answers never acted, but they leave the controller where T-0 found it.
        s0 = plant.state
        cd_answered = set(cd.commands["state_seq"].tolist()) if len(cd.commands.get("state_seq", ())) else set()
        for k in range(-cd.periods, 0):
            m = plant.measure()
            if k in cd_answered:
                retune.at(k, autopilot)
                angles = channel_angles(m)
                if previous_time_s is None and k != -cd.periods:
                    autopilot.prime(channel_angles(s0), angles)
                dt = k * period - previous_time_s if previous_time_s is not None else period
                autopilot(channel_angles(s0), angles, dt)
                previous_time_s = k * period
    # A recording that does not say how the wire carried the angles (None) is replayed with them
    # as recorded, and judged at the looser float tolerance.
    transport = run.run.get("transport")
    for k in range(n_steps + 1):
        states.append(plant.state)
        m = plant.measure()
        # What the autopilot received: past a half turn the wire's Euler angles wrap.
        m = (*angles_as_carried(transport, m[PHI], m[PSI], m[THETA]), *m[W_X:])
        if k in answered_set:
            retune.at(k, autopilot)
            # As the autopilot node: sample 0 keeps the derivative kick, joining later primes.
            if previous_time_s is None and k != 0:
                autopilot.prime(ref, channel_angles(m))
            t_s = k * period
            dt = t_s - previous_time_s if previous_time_s is not None else period
            u = autopilot(ref, channel_angles(m), dt)
            if not all(math.isfinite(d) for d in u):
                # The node answers nothing to a non-finite output, so it cannot have sent this one.
                raise ReplayError(f"the autopilot's answer to state {k} is not finite ({u}), where the recording "
                                  "holds an answer")
            computed[k] = clip3(u, limit)
            previous_time_s = t_s
        if k == n_steps:
            break
        pieces = []
        for offset, seq in by_step.get(k, ()):
            if seq < 0:
                cmd = failsafe.command
            else:
                if seq not in computed:
                    raise ReplayError(f"step {k} applied the answer to state {seq}, which the recording "
                                      "never received")
                cmd = failsafe.last_valid = computed[seq]
            pieces.append((offset, cmd))
        plant.step_timed(pieces)
    n = len(states)
    t = np.arange(n) * period
    state = np.array(states)
    recorded_states, _ = run.judged_states
    order = np.argsort(recorded_states["seq"], kind="stable")
    seqs = recorded_states["seq"][order]
    keep = seqs < n
    rec = np.full((n, 3), np.nan)
    for name, i in ANGLE_INDEX.items():
        rec[seqs[keep], i] = recorded_states[name][order][keep]
    metrics = {ch: step_metrics(t, state[:, ANGLE_SLOT[ch]], r) for ch, r in zip(CHANNELS, ref, strict=True)}
    rec_metrics = {ch: step_metrics(t, rec[:, ANGLE_SLOT[ch]], r) for ch, r in zip(CHANNELS, ref, strict=True)}
    return Replay(t, state, rec, metrics, rec_metrics, controller, config_source,
                  replay_tolerance_rad(transport))
