"""`hil replay`: a recorded flight's states sent to another autopilot build over the real wire.

A regression check for a team's flight software, open loop: the recording's states (the
countdown's too, as the autopilot saw them: measured, not true) go out in order over MAVLink
in lockstep pacing, after the announcement and the guidance the plant sent; each answer is
compared per channel with the command the recording holds for that state. The result names
the largest difference per channel and the first state where any channel differs by more
than the tolerance, with the state and both commands. Nothing of the autopilot's code is
needed: it is a process that speaks the wire contract (docs/wire-contract.md).

The default tolerance is two float32 steps of the largest control (full scale x 2^-23): what
the wire itself can move a command by. A build that computes the same numbers in double
precision passes with a difference of 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.offline.replay import ReplayError, parameter_changes, recorded_setup
from hil.rig.foreign import ForeignAutopilot, ForeignStartError, start_autopilot
from logs.recording import NotARecording, read_recording
from protocols.messages import Guidance, Health, Heartbeat, Mode, Node, PlantAnnouncement, SwingCommand, VehicleState
from rig_support.axes import CHANNELS

COMMAND_FIELDS = ("delta_theta_rad", "delta_psi_rad", "delta_phi_rad")
STATE_FIELDS = ("phi_rad", "psi_rad", "theta_rad", "w_x_rad_s", "w_y_rad_s", "w_z_rad_s")
HEARTBEAT_WAIT_S = 30.0
ANSWER_TIMEOUT_S = 1.0


class ReplayInputError(ValueError):
    """What `hil replay` cannot start with (one line, exit 2)."""


@dataclass
class Divergence:
    seq: int  # from T-0 (negative: the countdown)
    state: dict[str, float]
    recorded: tuple[float, float, float]
    replayed: tuple[float, float, float]


@dataclass
class WireReplay:
    states: int = 0
    answered: int = 0
    unanswered: list[int] = field(default_factory=list)
    max_difference_rad: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0.0))
    first_divergence: Divergence | None = None
    tolerance_rad: float = 0.0
    parameter_changes: int = 0  # the recording's, sent to the build's --gcs at the states they acted from
    parameter_problems: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return self.first_divergence is None and not self.unanswered and self.answered > 0 \
            and not self.parameter_problems

    def as_dict(self) -> dict[str, Any]:
        d = self.first_divergence
        return {"passed": self.passed, "states": self.states, "answered": self.answered,
                "unanswered": len(self.unanswered), "first_unanswered": self.unanswered[0] if self.unanswered else None,
                "tolerance_rad": self.tolerance_rad, "max_difference_rad": self.max_difference_rad,
                "first_divergence": None if d is None else vars(d), "parameter_changes": self.parameter_changes,
                "parameter_problems": self.parameter_problems}


def _recorded_exchanges(path: Path) -> tuple[Any, int, list[tuple[int, tuple[float, ...]]],
                                            dict[int, tuple[float, ...]], dict[int, list[tuple[str, float]]]]:
    """(scenario, countdown periods, states in order as (seq from T-0, the six values sent),
    commands by seq, parameter changes by the seq they acted from)."""
    try:
        run = read_recording(path)
    except NotARecording as exc:
        raise ReplayInputError(str(exc)) from None
    try:
        scenario = recorded_setup(run)[0]
    except ReplayError as exc:
        raise ReplayInputError(str(exc)) from None
    parts = [run.countdown] if run.countdown is not None else []
    states: dict[int, tuple[float, ...]] = {}
    commands: dict[int, tuple[float, ...]] = {}
    for part in [*parts, run]:
        s, c = part.states, part.commands
        for i, seq in enumerate(s.get("seq", np.empty(0)).tolist()):
            states.setdefault(seq, tuple(float(s[f][i]) for f in STATE_FIELDS))
        for i, seq in enumerate(c.get("state_seq", np.empty(0)).tolist()):
            commands.setdefault(seq, tuple(float(c[f][i]) for f in COMMAND_FIELDS))
    if not commands:
        raise ReplayInputError(f"{path}: the recording holds no commands: nothing to compare a build with")
    return (scenario, run.countdown.periods if run.countdown else 0, sorted(states.items()), commands,
            parameter_changes(run))


def _with_gcs(command: str, url: str) -> str:
    """The build's command with its ground-station link: {gcs} replaced, else --gcs URL appended."""
    return command.replace("{gcs}", url) if "{gcs}" in command else f"{command} --gcs {url}"


def replay_over_wire(path: str | Path, autopilot: str, port: int, tolerance_rad: float | None = None,
                     log: Any = None) -> WireReplay:
    """Send the recording's states to the autopilot started by `autopilot`, compare its answers."""
    from protocols.mavlink_link import MavlinkLink

    path = Path(path)
    if not path.exists():
        raise ReplayInputError(f"{path}: no such file")
    scenario, n_cd, states, recorded, changes = _recorded_exchanges(path)
    rate = scenario.rate_hz
    fs = scenario.swing_limit_rad
    result = WireReplay(tolerance_rad=fs * 2.0**-23 if tolerance_rad is None else tolerance_rad)
    link = MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{port}")
    client = None
    if changes:  # sent over the build's own ground-station link, as a ground station did
        from hil.rig.parameter_client import ParameterClient
        from hil.rig.processes import free_udp_port

        gcs_port = free_udp_port()
        autopilot = _with_gcs(autopilot, f"udpin:127.0.0.1:{gcs_port}")
        client = ParameterClient("127.0.0.1", gcs_port)
    try:
        build = start_autopilot(autopilot, port)
    except ForeignStartError as exc:
        link.close()
        if client is not None:
            client.close()
        raise ReplayInputError(str(exc)) from None
    try:
        await_heartbeat(link, build)
        link.announce(fs, rate)
        link.send(Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK))
        link.send(PlantAnnouncement(fs, rate))
        t0_us = round(n_cd * 1e6 / rate)
        flight = Guidance(*scenario.command.as_tuple(), t0_us)
        if n_cd:
            s0 = scenario.plant().state
            link.send(Guidance(s0[2], s0[1], s0[0]))
        link.send(flight)
        for seq, values in states:
            wire_seq = seq + n_cd
            if client is not None and seq in changes:
                _set_parameters(client, changes[seq], seq, result)
            result.states += 1
            link.send(VehicleState(wire_seq, round(wire_seq * 1e6 / rate), *values, 0))
            answer = _await_answer(link, wire_seq)
            if answer is None:
                result.unanswered.append(seq)
                continue
            result.answered += 1
            want = recorded.get(seq)
            if want is None:
                continue  # the recording lost this one's command: nothing to compare with
            got = answer.deltas_rad
            for ch, a, b in zip(CHANNELS, got, want):
                result.max_difference_rad[ch] = max(result.max_difference_rad[ch], abs(a - b))
            if result.first_divergence is None and any(abs(a - b) > result.tolerance_rad for a, b in zip(got, want)):
                result.first_divergence = Divergence(seq, dict(zip(STATE_FIELDS, values)), want, got)
        for _ in range(3):
            link.send(Heartbeat(Node.PLANT, Mode.STOPPED, Health.OK))
    finally:
        build.stop()
        link.close()
        if client is not None:
            client.close()
    return result


def _set_parameters(client: Any, changes: list[tuple[str, float]], seq: int, result: WireReplay) -> None:
    """The changes that acted from state `seq`, set before it is sent (each acts from the next state)."""
    from hil.rig.parameter_client import float32

    for name, value in changes:
        echoed = client.set(name, value)
        result.parameter_changes += 1
        if echoed is None or echoed != float32(value):
            why = "no answer" if echoed is None else f"refused (echoed {echoed:.9g})"
            result.parameter_problems.append(f"{name} = {value:.9g} at state {seq}: {why}")


def await_heartbeat(link: Any, build: ForeignAutopilot, timeout_s: float = HEARTBEAT_WAIT_S) -> None:
    """Until the build's first heartbeat (ReplayInputError if it exits or stays silent)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if build.process.poll() is not None:
            words = build.last_words()
            raise ReplayInputError(f"the autopilot exited with status {build.process.returncode} before its first "
                                   "heartbeat" + (f": {words}" if words else ""))
        got = link.recv(0.1)
        if got is not None and isinstance(got.message, Heartbeat) and got.message.node is Node.AUTOPILOT:
            return
    raise ReplayInputError(f"no heartbeat from the autopilot within {timeout_s:g} s")


def _await_answer(link: Any, wire_seq: int) -> SwingCommand | None:
    deadline = time.monotonic() + ANSWER_TIMEOUT_S
    while (remaining := deadline - time.monotonic()) > 0:
        got = link.recv(remaining)
        if got is not None and isinstance(got.message, SwingCommand) and got.message.state_seq == wire_seq:
            return got.message
    return None


def format_wire_replay(r: WireReplay) -> str:
    lines = [f"replayed {r.states} states, answered {r.answered}"
             + (f", {len(r.unanswered)} unanswered (first: state {r.unanswered[0]})" if r.unanswered else ""),
             "largest difference per channel [rad]: "
             + ", ".join(f"{ch} {v:.3g}" for ch, v in r.max_difference_rad.items())
             + f" (tolerance {r.tolerance_rad:.3g})"]
    if r.parameter_changes:
        lines.append(f"parameter changes sent at their recorded states: {r.parameter_changes}")
    lines += [f"FAIL: parameter change {p}" for p in r.parameter_problems]
    d = r.first_divergence
    if d is None:
        if r.passed:
            lines.append("PASS: every answer within the tolerance of the recorded command")
        elif r.unanswered or not r.answered:
            lines.append("FAIL: not every state was answered")
    else:
        state = ", ".join(f"{k} {v:.6g}" for k, v in d.state.items())
        recorded = ", ".join(f"{v:.9g}" for v in d.recorded)
        replayed = ", ".join(f"{v:.9g}" for v in d.replayed)
        lines.append(f"FAIL: first diverging state {d.seq} ({state}): recorded {recorded}, replayed {replayed}")
    return "\n".join(lines)


@dataclass
class FlyAgain:
    """`hil replay --fly`: the recorded scenario flown again in lockstep with another build."""

    recording_mode: str
    flown: str  # the new flight's recording
    metrics: dict[str, dict[str, tuple[float | None, float | None]]]  # channel -> metric -> (recorded, flown)
    tolerance: float
    exit_status: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    @property
    def differing(self) -> list[str]:
        return [f"{ch} {m}" for ch, ms in self.metrics.items() for m, (a, b) in ms.items()
                if (a is None) != (b is None) or (a is not None and b is not None and abs(a - b) > self.tolerance)]

    @property
    def passed(self) -> bool:
        # A realtime recording's timing is not flown again (lockstep): its metrics are shown, not judged.
        judged = self.recording_mode == "lockstep"
        return self.exit_status.get("plant") == 0 and bool(self.metrics) and not (judged and self.differing)

    def as_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "recording_mode": self.recording_mode, "flown": self.flown,
                "tolerance": self.tolerance, "exit_status": self.exit_status, "differing": self.differing,
                "metrics": {ch: {m: {"recorded": a, "flown": b} for m, (a, b) in ms.items()}
                            for ch, ms in self.metrics.items()}, "warnings": self.warnings}


FLY_METRICS = ("overshoot", "rise_time_s", "settling_time_s", "sse")


def fly_again(path: str | Path, autopilot: str, port: int, out: str | Path | None = None,
              tolerance: float | None = None) -> FlyAgain:
    """The recording's scenario, duration and countdown flown again over MAVLink in lockstep with the
    build; each step metric beside the recorded one."""
    import tempfile

    from hil.offline.replay import replay_tolerance_rad
    from hil.rig.rehearse import Rehearsal, run_rehearsal
    from logs.loop_metrics import run_results
    from plant_server.scenario import to_toml

    path = Path(path)
    if not path.exists():
        raise ReplayInputError(f"{path}: no such file")
    try:
        run = read_recording(path)
        _, _, controller, _ = recorded_setup(run)
    except (NotARecording, ReplayError) as exc:
        raise ReplayInputError(str(exc)) from None
    recorded = run_results(run)["results"].get(controller)
    if not recorded:
        raise ReplayInputError(f"{path}: the recording has no step metrics to compare a flight with")
    rate = float(run.run.get("rate_hz", 0) or 0)
    countdown_s = run.countdown.periods / rate if run.countdown is not None and rate else 0.0
    out_path = Path(out) if out else path.with_name(f"{path.stem}-flown-again.mcap")
    warnings = []
    if parameter_changes(run):
        warnings.append("the recording holds parameter changes a ground station made: they are not made again "
                        "in this flight (hil replay without --fly sends them)")
    with tempfile.TemporaryDirectory(prefix="hil-fly-") as tmp:
        scenario_path = Path(tmp) / "recorded-scenario.toml"
        scenario_path.write_text(to_toml(run.scenario), encoding="utf-8")
        res = run_rehearsal(Rehearsal(str(scenario_path), "mavlink", "lockstep", controller, str(out_path), port,
                                      duration_s=float(run.run["duration_s"]), countdown_s=countdown_s, quiet=True,
                                      autopilot_command=autopilot))
    flown = res.get("results", {}).get(controller, {})
    metrics = {ch: {m: (recorded.get(ch, {}).get(m), flown.get(ch, {}).get(m)) for m in FLY_METRICS}
               for ch in recorded}
    mode = run.run.get("mode", "?")
    if mode != "lockstep":
        warnings.append(f"the recording was flown {mode}: its timing is not flown again, so its metrics are shown "
                        "beside this flight's, not judged (hil review --replay-delays re-flies its timing)")
    tol = replay_tolerance_rad(run.run.get("transport")) if tolerance is None else tolerance
    return FlyAgain(mode, str(out_path), metrics, tol, res.get("exit_status", {}), warnings)


def format_fly_again(r: FlyAgain) -> str:
    from logs.tables import format_table

    rows = []
    for ch, ms in r.metrics.items():
        for m, (a, b) in ms.items():
            delta = "-" if a is None or b is None else f"{b - a:+.3g}"
            rows.append([ch, m, "-" if a is None else f"{a:.6g}", "-" if b is None else f"{b:.6g}", delta])
    lines = [f"flown again in lockstep with the build: {r.flown}",
             format_table(["channel", "metric", "recorded", "flown", "delta"], rows)]
    lines += [f"warning: {w}" for w in r.warnings]
    if r.exit_status.get("plant") != 0:
        lines.append(f"FAIL: the plant exited with status {r.exit_status.get('plant')}")
    elif r.recording_mode == "lockstep":
        lines.append(f"FAIL: metrics beyond {r.tolerance:g}: {', '.join(r.differing)}" if r.differing else
                     f"PASS: every metric within {r.tolerance:g} of the recorded one")
    return "\n".join(lines)
