"""The autopilot process loop: answer every state with a swing command.

It holds no scenario: the plant announces the full scale and loop rate and sends
the guidance (reference angles) on the link; each state is answered on the guidance that
applies to it (autopilot/guidance.py: the countdown's before T-0, the step's from T-0's
state). Watchdog: when no state has arrived for `stale_after_s` the node reports FAILSAFE
in its heartbeat (there is no state to answer, so it sends no commands) and logs the event;
when states return it restarts its controllers bumplessly and reports RUNNING again. While running, its
heartbeat goes out right after an answer, never ahead of one.

A run ends when the plant says so (its heartbeat reports STOPPED) or a plant starts anew
(INIT or WAITING): a long-lived autopilot (`--keep-running`) then starts the next run's
controllers exactly as a fresh process does, from rest with the step's derivative kick.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
from autopilot.filters import FilterError
from autopilot.gcs import ParameterChange, ParameterServer
from autopilot.guidance import GuidanceSchedule
from protocols.link import LOCKSTEP_SPIN_S, Link
from protocols.messages import (
    CommandFlags,
    Counters,
    Guidance,
    Health,
    Heartbeat,
    Mode,
    Node,
    ParameterValue,
    PlantAnnouncement,
    SwingCommand,
    VehicleState,
)
from rig_support.streaming_stats import StreamingQuantiles
from rig_support.swing import clip

_CLIPPED_FLAG = int(CommandFlags.CLIPPED)
_RUN_OVER = (Mode.STOPPED, Mode.INIT, Mode.WAITING)  # a plant heartbeat in these: no run is going on



@dataclass(frozen=True)
class NodeConfig:
    stale_after_s: float = 0.5
    heartbeat_period_s: float = 1.0
    exit_on_plant_stop: bool = True
    max_runtime_s: float | None = None
    lockstep_spin_s: float = LOCKSTEP_SPIN_S  # 0: never poll


@dataclass
class NodeStats:
    answered: int = 0
    clipped: int = 0
    non_finite: int = 0  # controller outputs that were not numbers: never sent
    unfiltered: int = 0  # states left unanswered: the filters cannot be designed at the plant's rate
    failsafe_engaged: int = 0
    compute_ns: StreamingQuantiles = field(default_factory=StreamingQuantiles)


class AutopilotNode:
    def __init__(self, link: Link, controller: AutopilotConfig, config: NodeConfig = NodeConfig(),
                 log: TextIO | None = None, gcs: ParameterServer | None = None) -> None:
        self.link = link
        self.controller_config = controller
        self.config = config
        self.log = log
        self.autopilot = AttitudeAutopilot(controller)
        self.guidance = GuidanceSchedule()
        self.full_scale_rad: float | None = None
        self.rate_hz: float | None = None
        self.mode = Mode.WAITING
        self.stats = NodeStats()
        self.stop_requested: str | None = None
        self._last_state: VehicleState | None = None
        self._last_state_mono = 0.0
        self._primed = False
        self._filter_problem: str | None = None
        self._next_heartbeat = 0.0
        self._cpu_start_s = time.process_time()
        self._run_start_mono = time.monotonic()
        # A ground station's parameter changes (autopilot/gcs.py): accepted between states, in force
        # from the next state answered, and reported to the plant for its recording.
        self.gcs = gcs
        self._pending: list[ParameterChange] = []
        self._reports_parameters = gcs is not None and link.transport != "can"
        self._parameters_reported = False
        if gcs is not None and not self._reports_parameters:
            self._say("CAN has no frame for parameter reports: the plant's recording will not hold the changes")

    def _say(self, text: str) -> None:
        if self.log is not None:
            print(f"autopilot: {text}", file=self.log, flush=True)

    def request_stop(self, why: str) -> None:
        self.stop_requested = why

    def _heartbeat(self, now: float) -> None:
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + self.config.heartbeat_period_s
        health = Health.DEGRADED if self.mode is Mode.FAILSAFE else Health.OK
        self.link.send(Heartbeat(Node.AUTOPILOT, self.mode, health))
        c = self.link.counters
        self.link.send(Counters(Node.AUTOPILOT, c.sent_total + 1, c.received_total, c.rejected_total))

    @property
    def reference(self) -> tuple[float, float, float] | None:
        """The reference in effect for the last state (or, before any, for time 0)."""
        return self.guidance.reference_at(self._last_state.sim_time_us if self._last_state else 0)

    @reference.setter
    def reference(self, value: tuple[float, float, float]) -> None:
        self.guidance.clear()
        self.guidance.add(Guidance(*value))

    def _answer(self, state: VehicleState) -> None:
        if self._filter_problem is not None:
            self.stats.unfiltered += 1
            return
        reference = self.guidance.reference_at(state.sim_time_us)
        assert reference is not None and self.full_scale_rad is not None
        angles = state.angles_rad
        prev = self._last_state
        if self._pending:
            self._apply_parameter_changes(state)
        if not self._primed:
            # A run starts at rest on a zero reference, so sample 0 keeps the paper's
            # derivative kick; joining later (or after a failsafe) starts bumplessly.
            if state.seq != 0:
                self.autopilot.prime(reference, angles)
            self._primed = True
        if prev is not None and state.sim_time_us > prev.sim_time_us:
            dt = (state.sim_time_us - prev.sim_time_us) * 1e-6
        else:
            dt = 1.0 / self.rate_hz if self.rate_hz else 1e-3
        t0 = time.perf_counter_ns()
        deltas = self.autopilot(reference, angles, dt)
        compute_ns = time.perf_counter_ns() - t0
        self._last_state = state
        if not all(math.isfinite(d) for d in deltas):
            # max/min would turn a NaN into full deflection; send nothing and let the
            # plant's watchdog see a missing answer instead.
            self.stats.non_finite += 1
            if self.stats.non_finite == 1:
                self._say(f"controller output {deltas} is not finite: state {state.seq} left unanswered")
            return
        fs = self.full_scale_rad
        clipped = [clip(d, fs) for d in deltas]
        flags = 0
        if clipped != list(deltas):
            flags = _CLIPPED_FLAG
            self.stats.clipped += 1
        self.link.send(SwingCommand(state.seq, state.sim_time_us, clipped[0], clipped[1], clipped[2],
                                    compute_ns // 1000, flags))
        self.stats.answered += 1
        self.stats.compute_ns.add(compute_ns)

    def _apply_parameter_changes(self, state: VehicleState) -> None:
        """The changes accepted since the last state, in force from this one (a period boundary)."""
        config = self._pending[-1].config  # each carries the ones before it
        self.autopilot.retune(config)
        self.controller_config = config
        count = len(self.gcs.parameters.names) if self.gcs else 0
        for change in self._pending:
            # The wire's seq counts from the countdown's first state; the plant's records from T-0.
            self._say(f"{change.name} {change.old!r} -> {change.new!r} from wire state {state.seq}")
            if self._reports_parameters:
                self.link.send(ParameterValue(change.name, change.new, change.index, count))
        self._pending = []

    def _report_parameters(self) -> None:
        """The whole list to this run's plant, once (its recording then holds the values in force)."""
        if self._parameters_reported or not self._reports_parameters or self.gcs is None:
            return
        p = self.gcs.parameters
        for i, name in enumerate(p.names):
            self.link.send(ParameterValue(name, p.values[name], i, len(p.names)))
        self._parameters_reported = True

    def _poll_gcs(self) -> None:
        assert self.gcs is not None
        self.gcs.heartbeat(self.mode)
        changes = self.gcs.poll()
        if changes:
            self._pending += changes

    def _filters_for(self, rate_hz: float) -> None:
        """Structural filters are designed for a rate: at another one, design them again (a
        section that cannot be leaves the states unanswered, said once)."""
        if not self.controller_config.filters.active or (rate_hz == self.autopilot.rate_hz
                                                          and self._filter_problem is None):
            return
        try:
            self.autopilot = AttitudeAutopilot(self.controller_config, rate_hz)
        except FilterError as exc:
            if self._filter_problem is None:
                self._say(f"the plant runs at {rate_hz:g} Hz, where the structural filters cannot be designed: "
                          f"{exc}; no state is answered")
            self._filter_problem = str(exc)
            return
        self._filter_problem = None
        self._primed = False
        if rate_hz != self.controller_config.filters.rate_hz:
            self._say(f"structural filters designed for the plant's {rate_hz:g} Hz (configured for "
                      f"{self.controller_config.filters.rate_hz:g} Hz)")

    def _new_run(self) -> None:
        """Forget the last run: the next state is answered as by a fresh process."""
        if self._last_state is None:
            return
        self.autopilot = AttitudeAutopilot(self.controller_config, self.autopilot.rate_hz)
        self.link.spin_s = 0.0  # the next run's pace is judged anew
        self._last_state = None
        self.guidance.clear()  # the next run's plant sends its own
        self._primed = False
        self._parameters_reported = False
        self._say("the plant's run ended: controllers reset for the next run")

    def _watchdog(self, now: float) -> None:
        if self.mode is Mode.RUNNING and now - self._last_state_mono > self.config.stale_after_s:
            self.mode = Mode.FAILSAFE
            self.stats.failsafe_engaged += 1
            self._primed = False
            self.link.spin_s = 0.0  # no states: nothing to poll for
            self._say(f"stale attitude: no state for {self.config.stale_after_s:g} s, FAILSAFE")
            self._next_heartbeat = 0.0

    def _poll_if_lockstep(self, state: VehicleState, now: float) -> None:
        """Poll for the next state (protocols/link.py) while states come faster than twice real
        time: the plant is in lockstep, waiting on each answer. (Judged by the pace on every
        transport: MAVLink's state message has no field for the plant's lockstep flag.) In realtime
        the next state is a period away; a lockstep plant slower than twice real time goes unpolled."""
        prev = self._last_state
        if prev is not None and state.sim_time_us > prev.sim_time_us:
            sim_gap_s = (state.sim_time_us - prev.sim_time_us) * 1e-6
            fast = now - self._last_state_mono < 0.5 * sim_gap_s
            self.link.spin_s = self.config.lockstep_spin_s if fast else 0.0
        self._last_state_mono = now

    def run(self) -> dict[str, Any]:
        start = self._run_start_mono = time.monotonic()
        self._cpu_start_s = time.process_time()
        outcome = "stopped"
        self._say(f"{self.controller_config.controller} controller on {self.link.transport}, waiting for the plant")
        while True:
            now = time.monotonic()
            if self.stop_requested:
                outcome = f"stopped by {self.stop_requested}"
                break
            if self.config.max_runtime_s is not None and now - start > self.config.max_runtime_s:
                outcome = "max runtime reached"
                break
            if self.mode is not Mode.RUNNING:
                self._heartbeat(now)  # while running, after each answer (below)
            self._watchdog(now)
            got = self.link.recv(0.05)
            if self.gcs is not None:
                self._poll_gcs()
            if got is None:
                continue
            msg = got.message
            if isinstance(msg, VehicleState):
                if self.guidance.reference_at(msg.sim_time_us) is None or self.full_scale_rad is None:
                    continue  # cannot answer before the plant said what to track and how to scale
                if self.mode is not Mode.RUNNING:
                    if self.mode is Mode.FAILSAFE:
                        self._say("attitude back, RUNNING")
                    self.mode = Mode.RUNNING
                    self._next_heartbeat = 0.0
                self._poll_if_lockstep(msg, time.monotonic())
                self._answer(msg)
                # In the slack after the answer: sent before it, the heartbeat would delay it.
                self._heartbeat(self._last_state_mono)
            elif isinstance(msg, Guidance):
                self.guidance.add(msg)
            elif isinstance(msg, PlantAnnouncement):
                self.full_scale_rad, self.rate_hz = msg.swing_full_scale_rad, msg.rate_hz
                self._filters_for(msg.rate_hz)
                if self.gcs is not None:
                    self.gcs.rate_hz = msg.rate_hz
                    self._report_parameters()
            elif isinstance(msg, Heartbeat) and msg.node is Node.PLANT and msg.mode in _RUN_OVER:
                if msg.mode is Mode.STOPPED and self.config.exit_on_plant_stop and self.stats.answered:
                    outcome = "plant stopped"
                    break
                self._new_run()
        self.mode = Mode.STOPPED
        self.link.send(Heartbeat(Node.AUTOPILOT, Mode.STOPPED, Health.OK))
        return self.summary(outcome)

    def summary(self, outcome: str) -> dict[str, Any]:
        p50, p99, pmax = self.stats.compute_ns.percentiles_us((50, 99, 100))
        return {
            "outcome": outcome,
            "controller": self.controller_config.controller,
            "answered": self.stats.answered,
            "clipped": self.stats.clipped,
            "non_finite": self.stats.non_finite,
            "unfiltered": self.stats.unfiltered,
            "failsafe_engaged": self.stats.failsafe_engaged,
            "parameter_sets": self.gcs.accepted if self.gcs else 0,
            "parameter_sets_refused": self.gcs.refused if self.gcs else 0,
            "compute_p50_us": p50, "compute_p99_us": p99, "compute_max_us": pmax,
            # This process's CPU (user + system) per answer, start-up included: what answering costs
            # (in lockstep, its polls for the next state too).
            "cpu_us_per_answer": (time.process_time() - self._cpu_start_s) / self.stats.answered * 1e6
            if self.stats.answered else None,
            # The whole of run(), from waiting for the plant to its stop: longer than the plant's
            # loop, so a sampler's count of this process is bounded by this, not by the plant's.
            "wall_time_s": time.monotonic() - self._run_start_mono,
            "link": self.link.counters.as_dict(),
            "faults": self.link.fault_counters,
        }
