"""The plant server loop: publish state k, take the command answering it, step.

Modes:
  lockstep  state k+1 is computed only once the command answering state k has arrived
            (deterministic; runs as fast as the two processes allow). A command that
            does not arrive within `command_timeout_s` is an explicit `command_timeout`
            event and the failsafe applies; while failsafe is engaged the plant steps
            at the real-time rate, so a dead autopilot neither stalls nor races the run.
  realtime  steps on absolute wall-clock deadlines. Misses, overruns and period lateness
            are counted and recorded.

When a command acts (plant_server/arbiter.py decides it, plant_server/command_timing.py queues).
Realtime, `arrival` (the default): each command takes effect at its receive time, measured
from the sampling instant of the period it lands in (the deadline at which that period's state
was taken), and the period is flown piecewise around it; an answer that lands after the deadline acts in the next
period at its offset. Realtime, `deadline`: the freshest command in by the deadline acts
over the whole period (the old rule, kept for comparison). Lockstep: the scenario's
modelled delay (default zero: the answer to state k acts from k T). The first realtime
period follows the rule too: the clock starts as state 0 is taken. Each step record lists
every command that took effect in the period with its offset and actuation delay.

Watchdog: the command is stale when the newest one answers a state more than
`stale_after_periods` old (realtime: event `watchdog_stale`; before the first command,
the run's start counts as one) or did not come in time
(lockstep: `command_timeout`). The failsafe then applies, `hold` (the last valid
command) or `neutral` (zero swing), from the next step on; it clears as soon as a
fresh command arrives. Both edges are events. A command that arrives answering an
older state than one already applied is discarded (`late_command`), never applied. The
summary counts the commands that never acted by why (`late_commands_by_reason`,
plant_server/arbiter.py): that one; one a newer command overtook under a modelled delay;
one still queued when a period was flown in failsafe.

A stop (signal) ends the run at once: in lockstep no step is taken for the state
whose answer was awaited, and no timeout or failsafe is recorded for it.

Realtime housekeeping (heartbeats, announcements, the status line) goes in the slack after
the answer to the current state, never between a step and the next state, and the busy-wait
before a deadline starts only once that answer is in: with the plant above the autopilot
in priority, either would otherwise delay the answer past the deadline.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

from logs.flags import (
    MISS_FLAG_SHARE,
    RECORDER_BEHIND_BYTES,
    failsafe_flags,
    recorder_flags,
    timing_flags,
    wrap_flags,
)
from logs.percentiles import percentiles_us
from logs.recorder import Recorder
from logs.schemas import StepRecord, actuation, true_state_document
from plant_server.actuator import saturated_channels
from plant_server.arbiter import CommandArbiter
from plant_server.command_timing import COMMAND_TIMINGS, Actuation, timed
from plant_server.failsafe import FAILSAFE_POLICIES, Failsafe
from plant_server.injection import Multisine, Sines
from plant_server.pacing import PacerStats, RealtimePacer
from plant_server.scenario import Scenario
from plant_server.vehicle import Command, ModelDomainError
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
    StateFlags,
    SwingCommand,
    VehicleState,
)
from protocols.validate import attitude_leaves_the_wire
from rig_support.axes import CHANNELS, PHI, PSI, THETA, channel_angles
from rig_support.streaming_stats import StreamingQuantiles

MODES = ("realtime", "lockstep")
STOP_POLL_S = 0.1
# Below this backlog a lockstep plant that stopped polling while its recorder was behind polls
# again: resuming at the threshold that stopped it, polling's own cost to the recorder would
# toggle it every status period.
POLL_AGAIN_BELOW_BYTES = RECORDER_BEHIND_BYTES // 4


@dataclass(frozen=True)
class ServerConfig:
    mode: str = "realtime"
    wait_for_autopilot_s: float = 30.0
    command_timeout_s: float = 1.0  # lockstep
    stale_after_periods: int = 5  # realtime
    failsafe: str = "hold"
    heartbeat_period_s: float = 1.0
    guidance_period_s: float = 0.5
    status_period_s: float = 1.0
    heartbeat_lost_after_s: float = 3.0
    drain_s: float = 1.0  # after the run: wait this long for the autopilot's last words
    command_timing: str = "arrival"  # realtime: "arrival" or "deadline"
    lockstep_spin_s: float = LOCKSTEP_SPIN_S  # 0: block at once
    # A loop-break multisine on the pitch command (hil margins --measure): (w rad/s, amplitude rad, phase rad).
    multisine: Sines = ()

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.command_timing not in COMMAND_TIMINGS:
            raise ValueError(f"command timing must be one of {COMMAND_TIMINGS}, got {self.command_timing!r}")
        if self.failsafe not in FAILSAFE_POLICIES:
            raise ValueError(f"failsafe must be one of {FAILSAFE_POLICIES}, got {self.failsafe!r}")


class NoAutopilot(RuntimeError):
    pass


# Recorded but not printed: those that can come once a period (summed on the status line)
# and the end record (the summary says it).
_UNPRINTED_EVENTS = frozenset({"rejected", "deadline_miss", "late_command", "watchdog_stale", "run_end"})
_LOCKSTEP_FLAG, _FAILSAFE_FLAG, _SATURATED_FLAG = int(StateFlags.LOCKSTEP), int(StateFlags.FAILSAFE), \
    int(StateFlags.SATURATED)
_CLIPPED_FLAG = int(CommandFlags.CLIPPED)
# A run that spent more than this share of its steps in failsafe did not test the autopilot.
FAILSAFE_WARN_SHARE = 0.5


@dataclass
class CountdownStats:
    """The exchanges before T-0: reviewed on their own, never in the step metrics."""

    periods: int = 0
    answered: int = 0
    timeouts: int = 0  # lockstep: countdown states left unanswered within the timeout
    latency_ns: StreamingQuantiles = field(default_factory=StreamingQuantiles)
    pacer: PacerStats | None = None  # realtime: the countdown's deadlines

    def summary(self, period_s: float) -> dict[str, Any]:
        p50, p99, pmax = self.latency_ns.percentiles_us((50, 99, 100))
        pacer = self.pacer
        return {"periods": self.periods, "duration_s": self.periods * period_s, "answered": self.answered,
                "timeouts": self.timeouts, "latency_p50_us": p50, "latency_p99_us": p99, "latency_max_us": pmax,
                "deadline_misses": pacer.misses if pacer is not None else None}


@dataclass
class RunStats:
    steps: int = 0
    latency_ns: StreamingQuantiles = field(default_factory=StreamingQuantiles)
    command_timeouts: int = 0
    watchdog_stale: int = 0  # realtime: the newest command was too old; failsafe engaged
    clipped_commands: int = 0  # applied commands the autopilot flagged as clipped to full scale (CAN)
    attitude_wrapped: int = 0  # times the sent attitude left the range the wire carries as itself
    behind_windows: int = 0  # realtime status windows with more than MISS_FLAG_SHARE of their periods late
    windows: int = 0
    # Per channel: periods saturated (at the position limit, or commanded at full scale).
    saturated: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))


class PlantServer:
    def __init__(self, scenario: Scenario, link: Link, config: ServerConfig, recorder: Recorder | None = None,
                 log: TextIO | None = None) -> None:
        self.scenario = scenario
        self.link = link
        self.config = config
        self.recorder = recorder
        self.log = log
        # Called once the autopilot has connected, the loop about to close (the CLI's ready file).
        self.on_connected: Callable[[], None] | None = None
        self.plant = scenario.plant()
        self.period_s = self.plant.period_s
        self._period_ns = round(self.period_s * 1e9)
        # The countdown: states -n .. -1 of the vehicle held at its initial state, answered and
        # never flown; on the link each state's seq counts from the countdown's first (seq =
        # k + n, time_usec from it), so the wire's numbers never go negative.
        self.countdown_periods = scenario.countdown_periods(config.mode)
        self.countdown = CountdownStats()
        n = self.countdown_periods
        self._wire_t0_us = round(n * 1e6 / scenario.rate_hz)
        # MAVLink carries when the flight's guidance applies; on CAN it is sent just before T-0.
        self._flight_guidance = Guidance(*scenario.command.as_tuple(),
                                         self._wire_t0_us if link.guidance_carries_time else 0)
        s0 = self.plant.state
        self.guidance = Guidance(*channel_angles(s0)) if n else self._flight_guidance
        self._k = -n  # the period being flown (negative: the countdown)
        self._scratch = scenario.plant() if n else None  # flown through the countdown to keep its path warm
        self.stats = RunStats()
        self.stop_requested: str | None = None
        self.mode = Mode.INIT
        self._period_start_ns = 0  # realtime: the wall instant of the current period's start
        self._acting_seq: int | None = None  # the state the command in effect answers
        self._injection = Multisine(config.multisine, self.period_s) if config.multisine else None
        delay = scenario.command_delay
        self.arbiter: CommandArbiter[SwingCommand] = CommandArbiter(config.mode, config.command_timing, delay,
                                                                    self.period_s)
        self.failsafe = Failsafe(config.failsafe)
        self._state_tx_ns: dict[int, int] = {}
        self._last_latency_ns = 0
        self._autopilot_seen_ns: int | None = None
        self._parameters: dict[str, float] = {}  # as the autopilot reported them (ParameterValue)
        self._parameters_recorded = False
        self._parameter_changes: list[tuple[str, float, float]] = []  # to record with the next command
        self._autopilot_lost = False
        self._next_heartbeat = 0.0
        self._next_guidance = 0.0
        self._next_status = 0.0
        self._status_latency: list[int] = []
        self._status_mark = (time.monotonic(), 0, 0)  # (when, step, deadline misses) at the last status
        self._behind = False
        self._countdown_silent = False  # the last countdown state went unanswered
        self._wrapped = False  # the attitude just sent is beyond what the wire carries as itself
        self._recorder_behind = False
        self._cpu_s = 0.0
        self._pacer = RealtimePacer(self.period_s)
        percentiles_us([0])  # its first call loads numpy's percentile code: about 7 ms, not in the loop
        link.announce(scenario.swing_limit_rad, scenario.rate_hz)

    # -- small helpers -----------------------------------------------------------------
    def _event(self, kind: str, **fields: Any) -> None:
        if self.recorder is not None:
            self.recorder.event(time.monotonic_ns(), kind, **fields)
        if self.log is not None and kind not in _UNPRINTED_EVENTS:
            detail = " ".join(f"{k}={v}" for k, v in fields.items())
            print(f"plant-server: {kind} {detail}".rstrip(), file=self.log, flush=True)

    def request_stop(self, why: str) -> None:
        self.stop_requested = why

    def _send_announcements(self) -> None:
        # Heartbeat first: the autopilot binds to the plant on it, then takes what follows.
        self.link.send(Heartbeat(Node.PLANT, self.mode, Health.DEGRADED if self.failsafe.engaged else Health.OK))
        self.link.send(PlantAnnouncement(self.scenario.swing_limit_rad, self.scenario.rate_hz))
        self.link.send(self.guidance)
        if self._k < 0 and self.link.guidance_carries_time:
            self.link.send(self._flight_guidance)

    def _periodic(self) -> None:
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.config.heartbeat_period_s
            health = Health.DEGRADED if self.failsafe.engaged else Health.OK
            self.link.send(Heartbeat(Node.PLANT, self.mode, health))
            self.link.send(PlantAnnouncement(self.scenario.swing_limit_rad, self.scenario.rate_hz))
            c = self.link.counters
            self.link.send(Counters(Node.PLANT, c.sent_total + 1, c.received_total, c.rejected_total))
            if self._autopilot_seen_ns is not None and not self._autopilot_lost and \
                    time.monotonic_ns() - self._autopilot_seen_ns > self.config.heartbeat_lost_after_s * 1e9:
                self._autopilot_lost = True
                self._event("heartbeat_lost", seq=self.plant.step_index)
        if now >= self._next_guidance:
            self._next_guidance = now + self.config.guidance_period_s
            self.link.send(self.guidance)
            if self._k < 0 and self.link.guidance_carries_time:
                self.link.send(self._flight_guidance)  # ahead: it applies from T-0's state only
        if now >= self._next_status:
            self._next_status = now + self.config.status_period_s
            self._status_window(now)

    def _status_window(self, now: float) -> None:
        """Once a status period: judge the window just flown (behind its clock? the recorder
        behind the plant?) while the run goes on, and print the status line."""
        t0, k0, m0 = self._status_mark
        k, misses = self._k, self._pacer.stats.misses
        self._status_mark = (now, k, misses)
        window_misses = misses - m0
        # Judged from T-0 on: the countdown's deadlines are its own (CountdownStats).
        if self.config.mode == "realtime" and k > k0 >= 0:
            self.stats.windows += 1
            behind = window_misses > MISS_FLAG_SHARE * (k - k0)
            self.stats.behind_windows += behind
            if behind != self._behind:
                self._behind = behind
                self._event("falling_behind" if behind else "caught_up", seq=k,
                            detail=f"{window_misses} of the last {k - k0} periods missed their deadline")
        backlog = self.recorder.backlog_bytes if self.recorder is not None else 0
        if (backlog >= RECORDER_BEHIND_BYTES) != self._recorder_behind:
            self._recorder_behind = not self._recorder_behind
            self._event("recorder_behind" if self._recorder_behind else "recorder_caught_up", seq=k,
                        detail=f"backlog {backlog / 2**20:.1f} MiB held in the plant")
        if self.config.mode == "lockstep":
            # While both ends poll, the recorder gets a core only when one of them yields: behind,
            # the plant blocks for its answers, and its core is the recorder's while the autopilot
            # computes (the autopilot polls on), until the backlog is well down.
            if backlog >= RECORDER_BEHIND_BYTES:
                self.link.spin_s = 0.0
            elif backlog < POLL_AGAIN_BELOW_BYTES:
                self.link.spin_s = self.config.lockstep_spin_s
        if self.log is None:
            return
        rate = (k - k0) / (now - t0) if now > t0 else 0.0
        p50, p99 = percentiles_us(self._status_latency)
        self._status_latency.clear()
        lat = "-" if p50 is None else f"{p50:.0f}/{p99:.0f} us"
        behind_note = " BEHIND" if self._behind else ""
        rec = f" rec backlog {backlog >> 10} KiB" if backlog >= RECORDER_BEHIND_BYTES else ""
        print(f"plant-server: t={k * self.period_s:7.3f} s step {k:7d} "
              f"rate {rate:8.1f} Hz misses {misses} (+{window_misses}){behind_note} latency p50/p99 {lat} "
              f"rejected {self.link.counters.rejected_total} late {self.arbiter.late.total} "
              f"stale {self.stats.watchdog_stale} failsafe {'ON' if self.failsafe.engaged else 'off'}{rec}",
              file=self.log, flush=True)

    # -- receiving ---------------------------------------------------------------------
    def _handle_one(self, timeout_s: float) -> SwingCommand | None:
        """Receive at most one message and act on it; returns a newly latched command."""
        got = self.link.recv(timeout_s)
        if got is None:
            return None
        msg = got.message
        if isinstance(msg, SwingCommand):
            if self.countdown_periods:
                msg = replace(msg, state_seq=msg.state_seq - self.countdown_periods)  # from T-0
            if self._parameter_changes:
                self._record_parameter_changes(msg.state_seq)
            # Realtime past the first period, and not the countdown's: held for the arrival rule.
            queue = bool(self._pacer.deadline_ns) and msg.state_seq >= 0
            applied = self.arbiter.latched_seq
            if not self.arbiter.receive(msg, got.rx_time_ns, queue):
                self._event("late_command", seq=self.plant.step_index,
                            detail=f"answers state {msg.state_seq}, already applied {applied}")
                return None
            tx = self._state_tx_ns.pop(msg.state_seq, None)
            if tx is not None:
                lat = got.rx_time_ns - tx
                self._last_latency_ns = lat
                (self.stats if msg.state_seq >= 0 else self.countdown).latency_ns.add(lat)
                if self.log is not None:  # only the status line drains this
                    self._status_latency.append(lat)
            return msg
        if isinstance(msg, ParameterValue):
            self._on_parameter(msg)
            return None
        if isinstance(msg, Heartbeat) and msg.node is Node.AUTOPILOT:
            was_lost = self._autopilot_lost
            if was_lost:
                self._autopilot_lost = False
                self._event("heartbeat_recovered", seq=self._k)
            if self._autopilot_seen_ns is None or was_lost or msg.mode in (Mode.INIT, Mode.WAITING):
                # A (re)started autopilot, or one back after its heartbeats stopped, needs scale
                # and reference now, not with the next periodic sends (was_lost is read before
                # the flag is cleared for that).
                self._send_announcements()
            self._autopilot_seen_ns = got.rx_time_ns
        return None

    def _on_parameter(self, p: ParameterValue) -> None:
        """The autopilot's parameters (autopilot/parameters.py): its list, once complete, as one
        event; a changed value as a change acting from the next command's state (the autopilot
        reports it just before that answer)."""
        old = self._parameters.get(p.name)
        self._parameters[p.name] = p.value
        if old is None:
            if len(self._parameters) == p.count and not self._parameters_recorded:
                self._parameters_recorded = True
                # A copy: the recorder may hold the event in its backlog while later changes arrive.
                self._event("autopilot_parameters", detail=f"{p.count} parameters reported",
                            values=dict(self._parameters))
        elif p.value != old:
            self._parameter_changes.append((p.name, old, p.value))

    def _record_parameter_changes(self, state_seq: int) -> None:
        for name, old, new in self._parameter_changes:
            self._event("parameter_set", seq=state_seq, name=name, old=old, new=new,
                        detail=f"{name} {old:.9g} -> {new:.9g} from state {state_seq}")
        self._parameter_changes = []

    def wait_for_autopilot(self) -> None:
        self.mode = Mode.WAITING
        deadline = time.monotonic() + self.config.wait_for_autopilot_s
        while self._autopilot_seen_ns is None:
            if self.stop_requested:
                raise NoAutopilot(f"stopped by {self.stop_requested} while waiting for the autopilot")
            if time.monotonic() > deadline:
                heard = self.link.unbound_report()
                raise NoAutopilot(f"no autopilot heartbeat within {self.config.wait_for_autopilot_s:g} s "
                                  f"on {self.link.transport}" + (f"; {heard}" if heard else ""))
            self._handle_one(0.1)
        self._event("autopilot_connected")
        if self.on_connected is not None:
            self.on_connected()
        self._send_announcements()

    # -- stepping ----------------------------------------------------------------------
    def _publish(self, k: int) -> None:
        self._k = k
        wire_seq = k + self.countdown_periods
        t_us = round(wire_seq * 1e6 / self.scenario.rate_hz)
        s = self.plant.measure()  # what the autopilot's sensors give it (the true state without a model)
        # Plain ints: IntFlag arithmetic costs microseconds a period.
        flags = _LOCKSTEP_FLAG if self.config.mode == "lockstep" else 0
        if self.failsafe.engaged:
            flags |= _FAILSAFE_FLAG
        if any(self.plant.limits_active[1]):
            flags |= _SATURATED_FLAG
        state = VehicleState(wire_seq, t_us, *s, flags)  # the state's slots are the message's fields, in order
        if self.recorder is not None and (self.scenario.sensors.enabled or self.scenario.structure.active):
            self.recorder.true_state(time.monotonic_ns(), true_state_document(wire_seq, t_us, self.plant.state))
        t = self.link.send(state)
        if self.recorder is not None:
            self.recorder.commit()  # now, while the autopilot computes its answer (never blocks)
        if attitude_leaves_the_wire(self.link.transport, s[PHI], s[PSI], s[THETA]) != self._wrapped:
            self._wrapped = not self._wrapped
            if self._wrapped:
                self.stats.attitude_wrapped += 1
                self._event("attitude_wrapped", seq=k,
                            detail=f"phi/psi/theta {s[PHI]:.3f}/{s[PSI]:.3f}/{s[THETA]:.3f} rad: past what "
                            f"{self.link.transport} carries as itself: the autopilot sees other angles")
        self._state_tx_ns[k] = t
        if len(self._state_tx_ns) > 4096:
            self._state_tx_ns.pop(next(iter(self._state_tx_ns)))

    def _fresh(self, k: int, commands: list[tuple[float, SwingCommand]]) -> list[Actuation[Command]]:
        """Valid commands taking effect in period k at their offsets (none: the one in effect holds)."""
        if not commands:
            self.failsafe.idle()
            return []
        if self.failsafe.clear():
            self._event("failsafe_cleared", seq=k)
        out = []
        for offset_s, cmd in commands:
            if cmd.flags & _CLIPPED_FLAG:
                self.stats.clipped_commands += 1
            out.append(Actuation(offset_s, cmd.deltas_rad, cmd.state_seq))
        self.failsafe.last_valid = out[-1].command
        return out

    def _failsafe_actuation(self, k: int) -> list[Actuation[Command]]:
        if self.failsafe.engage():
            self._event("failsafe_engaged", seq=k, detail=f"policy {self.failsafe.policy}")
        self.arbiter.in_failsafe()
        return [Actuation(0.0, self.failsafe.command, None)]

    def _realtime_actuations(self, k: int, fresh: bool) -> list[Actuation[Command]]:
        """Period k's commands under the realtime rule; moves the period start on."""
        start_ns = self._period_start_ns
        end_ns = start_ns + self._pacer.period_ns
        self._period_start_ns = self._pacer.deadline_ns - self._pacer.period_ns
        due = self.arbiter.realtime(start_ns, end_ns, fresh)
        if not fresh:
            return self._failsafe_actuation(k)
        return self._fresh(k, due)

    def _lockstep_actuations(self, k: int, cmd: SwingCommand) -> list[Actuation[Command]]:
        return self._fresh(k, self.arbiter.lockstep(k, cmd))

    def _hold(self, k: int, answered: bool) -> None:
        """A countdown period: the vehicle stays as it is (no integration, no disturbance, no
        step record); the answer, if it came, is counted and never acts."""
        self.countdown.periods += 1
        self.countdown.answered += answered
        self._countdown_silent = not answered
        self._keep_warm()
        if self._period_start_ns:  # realtime, arrival rule: the next period starts at this deadline
            self._period_start_ns = self._pacer.deadline_ns - self._pacer.period_ns

    def _keep_warm(self) -> None:
        """Fly a scratch plant's period, split by a command as T-0's will be, and discard it: a
        step path left unused through the countdown ran its first period some 80-300 us slower
        (cold caches), which lengthened the first command in effect: the PD's 357 rad kick."""
        try:
            self._scratch.step_timed(((0.5 * self.period_s, (0.0, 0.0, 0.0)),))
        except ModelDomainError:
            self._scratch = self.scenario.plant()

    def _lift_off(self) -> None:
        """T-0, before its state goes out: the flight's guidance from this state on. A link that
        carries a guidance's start time (MAVLink) has had it since the countdown; on one that
        does not (CAN) it goes now, just before the state, and applies from the next state read.
        Nothing else here: whatever delays the T-0 state lengthens the first command in effect."""
        self.guidance = self._flight_guidance
        if not self.link.guidance_carries_time:
            self.link.send(self.guidance)

    def _lifted_off(self) -> None:
        """T-0, its state sent: the deadlines' count starts again from T-0's period."""
        if self.config.mode == "realtime":
            self.countdown.pacer, self._pacer.stats = self._pacer.stats, PacerStats()
        self._status_mark = (time.monotonic(), 0, 0)  # the first flight window starts here
        self._event("lift_off", seq=0, detail=f"after a countdown of {self.countdown_periods} periods, "
                                               f"{self.countdown.answered} answered")

    def _step(self, k: int, actuations: list[Actuation[Command]], late_ns: int | None) -> None:
        if self._injection is not None:
            actuations, d = self._injection(k, actuations, self._acting_seq)
            if self.recorder is not None:
                self.recorder.injection(time.monotonic_ns(), k, (d, 0.0, 0.0))
        clipped_before = self.stats.clipped_commands
        self.plant.step_timed(timed(actuations))
        if actuations:
            self._acting_seq = actuations[-1].state_seq
        rate_limited, position_limited = self.plant.limits_active
        # A command held at full scale is saturated, whatever the transport: within one
        # received step of it (CAN quantises toward zero there), or at the stop.
        at_full_scale = self.scenario.swing_limit_rad - self.link.deflection_step_rad
        channels = saturated_channels(position_limited, [self.plant.commanded, *(a.command for a in actuations)],
                                      at_full_scale)
        for name, flag in zip(CHANNELS, channels):
            self.stats.saturated[name] += flag
        saturated = any(channels) or self.stats.clipped_commands != clipped_before
        self.stats.steps += 1
        if self.recorder is not None:
            self.recorder.step(time.monotonic_ns(), StepRecord(
                k, round(k * 1e6 / self.scenario.rate_hz), tuple(self.plant.applied), self.plant.commanded,
                self._acting_seq, self.failsafe.engaged, saturated, rate_limited, position_limited, late_ns,
                tuple(actuation(k, self._period_ns, round(a.offset_s * 1e9), a.state_seq) for a in actuations),
                channels))

    def _failsafe_wait_s(self) -> float:
        """Lockstep in failsafe: how long to wait for a fresh answer before stepping on. A
        period, so a dead autopilot neither stalls nor races the run; but at least twice the
        last latency measured, or an alive autopilot behind a slow network (answers taking
        longer than a period) could never catch up after one lost command. Once the autopilot's
        heartbeats stop too, it is dead: a period."""
        if self._autopilot_lost:
            return self.period_s
        return min(self.config.command_timeout_s, max(self.period_s, 2e-9 * self._last_latency_ns))

    def _lockstep_period(self, k: int) -> None:
        silent = self.failsafe.engaged or (k < 0 and self._countdown_silent)
        timeout = self._failsafe_wait_s() if silent else self.config.command_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            # In slices: a stop must not wait out a long command timeout.
            cmd = self._handle_one(min(STOP_POLL_S, max(0.0, deadline - time.monotonic())))
            if cmd is not None and cmd.state_seq == k:
                if k < 0:
                    self._hold(k, True)
                else:
                    self._step(k, self._lockstep_actuations(k, cmd), None)
                return
            if cmd is not None:
                self.arbiter.flown_without(k, cmd)
            if self.stop_requested:
                return  # a stop is not a lost command
            if time.monotonic() >= deadline:
                break
        if k < 0:
            if not self._countdown_silent:
                self._event("countdown_timeout", seq=k, detail=f"no answer to countdown state {k} within {timeout:g} s")
            self.countdown.timeouts += 1
            self._hold(k, False)
            return
        if not self.failsafe.engaged:
            self.stats.command_timeouts += 1
            self._event("command_timeout", seq=k, detail=f"no command for state {k} within {timeout:g} s")
        self._step(k, self._failsafe_actuation(k), None)

    def _realtime_period(self, k: int) -> None:
        pacer = self._pacer
        answered = False  # the command answering state k is in: nothing fresher can come
        housekept = False
        while True:
            if answered and not housekept:
                # Heartbeats, announcements and the status line go in the slack after the
                # answer: sent before a state, the autopilot would decode them first.
                self._periodic()
                housekept = True
            budget = pacer.wait_budget_s()
            if budget <= 0.0:
                break
            cmd = self._handle_one(budget)
            answered = answered or (cmd is not None and cmd.state_seq == k)
        # The last stretch before the deadline: block on the link while the answer is still
        # due, since a busy-wait here, at the plant's higher priority, would starve an
        # autopilot sharing its core and so make the answer miss the deadline; once it is in,
        # spin on the clock alone, because a blocking wake-up can come tens of us late.
        while not answered:
            remaining_ns = pacer.deadline_ns - time.monotonic_ns()
            if remaining_ns <= 0:
                break
            cmd = self._handle_one(remaining_ns / 1e9)
            answered = cmd is not None and cmd.state_seq == k
        pacer.spin_until_deadline()
        lateness_ns = pacer.mark_step()  # the plant's own: how far past its deadline this step went
        if lateness_ns > pacer.tolerance_ns:
            self._event("deadline_miss", seq=k, detail=f"{lateness_ns / 1e3:.0f} us late")
        if k < 0:
            self._hold(k, answered)
            if not housekept:
                self._periodic()
            return
        age = self.arbiter.age(k)
        fresh = age <= self.config.stale_after_periods
        if not fresh and not self.failsafe.engaged:
            self.stats.watchdog_stale += 1
            self._event("watchdog_stale", seq=k, detail=f"newest command answers state {k - age}"
                        if self.arbiter.latched is not None else f"no command in the first {k + 1} periods")
        self._step(k, self._realtime_actuations(k, fresh), lateness_ns)
        if not housekept:
            self._periodic()  # no answer this period: heartbeats must go on all the same

    def run(self) -> dict[str, Any]:
        """Wait for the autopilot, run the scenario, return the summary (raises NoAutopilot)."""
        self.wait_for_autopilot()
        self._next_status = time.monotonic() + self.config.status_period_s
        self._status_mark = (time.monotonic(), -self.countdown_periods, 0)
        self.mode = Mode.RUNNING
        self.link.send(Heartbeat(Node.PLANT, self.mode, Health.OK))
        n = self.scenario.steps
        outcome = "completed"
        start = time.monotonic()
        cpu_start = time.process_time()
        if self.config.mode == "lockstep":
            self.link.spin_s = self.config.lockstep_spin_s  # (the recorder cannot be behind yet)
        if self.config.mode == "realtime" and self.config.command_timing == "arrival":
            # The clock starts as the first state is taken (the countdown's, if any), so its
            # answer acts at its own latency like every other (a cold first answer shows, as it
            # would on the bench; the countdown is there so that none is cold at T-0).
            self._period_start_ns = self._pacer.start() - self._pacer.period_ns
        try:
            for k in range(-self.countdown_periods, n):
                if self.stop_requested:
                    outcome = f"stopped by {self.stop_requested}"
                    break
                if self.recorder is not None and self.recorder.failed:
                    outcome = f"recording failed: {self.recorder.failed}"
                    break
                if k == 0 and self.countdown_periods:
                    self._lift_off()
                    start, cpu_start = time.monotonic(), time.process_time()
                self._publish(k)
                if k == 0 and self.countdown_periods:
                    self._lifted_off()
                if self.config.mode == "lockstep":
                    self._lockstep_period(k)
                    self._periodic()
                elif k == -self.countdown_periods and not self._pacer.deadline_ns:
                    # The deadline rule: the real-time clock starts once the loop is closed,
                    # or a cold first answer would miss the deadline and hold the first
                    # command (the PD's kick) twice.
                    self._lockstep_period(k)
                    self._period_start_ns = self._pacer.start() - self._pacer.period_ns
                else:
                    self._realtime_period(k)
            else:
                self._publish(n)  # the final state, so the recording ends on t = duration
        except ModelDomainError as exc:
            outcome = f"diverged: {exc}"
            self._event("model_domain_error", seq=self.plant.step_index, detail=str(exc))
        finally:
            self.link.spin_s = 0.0  # the drain, and whatever the link serves after the run, block
        wall = time.monotonic() - start
        self._cpu_s = time.process_time() - cpu_start
        self.mode = Mode.STOPPED
        for _ in range(3):
            self.link.send(Heartbeat(Node.PLANT, Mode.STOPPED, Health.OK))
        self._drain()
        summary = self.summary(outcome, wall)
        # The review tells a finished run from a killed one by this record.
        self._event("run_end", seq=self.plant.step_index, detail=outcome, steps=self.stats.steps,
                    planned_steps=n)
        return summary

    def _drain(self) -> None:
        """Keep receiving (and so recording) until the autopilot says it stopped, so the
        answer to the last state and its final heartbeat are in the recording too."""
        deadline = time.monotonic() + self.config.drain_s
        while time.monotonic() < deadline:
            got = self.link.recv(max(0.0, deadline - time.monotonic()))
            if got is not None and isinstance(got.message, Heartbeat) and got.message.node is Node.AUTOPILOT \
                    and got.message.mode is Mode.STOPPED:
                return

    def summary(self, outcome: str, wall_s: float) -> dict[str, Any]:
        p50, p99, pmax = self.stats.latency_ns.percentiles_us((50, 99, 100))
        pacer = self._pacer.stats
        jitter = pacer.lateness_ns.percentiles_us((99,))[0] if self.config.mode == "realtime" else None
        return {
            "outcome": outcome,
            "mode": self.config.mode,
            "transport": self.link.transport,
            "steps": self.stats.steps,
            "sim_time_s": self.plant.time_s,
            "wall_time_s": wall_s,
            "achieved_rate_hz": self.stats.steps / wall_s if wall_s > 0 else None,
            "realtime_factor": self.plant.time_s / wall_s if wall_s > 0 else None,
            # This process's CPU (user + system) per step: the loop's own cost, without its blocked
            # waits (a lockstep plant's polls are in it: polling, its CPU is about its wall time).
            "cpu_us_per_step": self._cpu_s / self.stats.steps * 1e6 if self.stats.steps else None,
            # Lockstep: how long each wait polled before blocking (its windows that ran out are
            # link.polls_run_out).
            "lockstep_spin_us": self.config.lockstep_spin_s * 1e6 if self.config.mode == "lockstep" else None,
            "deadline_misses": pacer.misses, "overruns": pacer.overruns,
            "lateness_p99_us": jitter,
            "latency_p50_us": p50, "latency_p99_us": p99, "latency_max_us": pmax,
            "latency_samples": len(self.stats.latency_ns),
            "failsafe_engaged": self.failsafe.engagements, "failsafe_steps": self.failsafe.steps,
            "command_timeouts": self.stats.command_timeouts, "late_commands": self.arbiter.late.total,
            "late_commands_by_reason": self.arbiter.late.as_dict(),
            "watchdog_stale": self.stats.watchdog_stale,
            # Realtime: the share of status windows (one a status period) with more than
            # MISS_FLAG_SHARE of their periods late, i.e. how much of the run was flown behind.
            "behind_windows": self.stats.behind_windows, "status_windows": self.stats.windows,
            "status_window_s": self.config.status_period_s,
            "recorder_backlog_max_bytes": self.recorder.backlog_max_bytes if self.recorder is not None else 0,
            "non_finite_commands": self.plant.non_finite_counts,
            "saturation_counts": dict(self.stats.saturated),
            "position_limit_counts": self.plant.saturation_counts,
            "rate_limit_counts": self.plant.rate_limit_counts,
            "clipped_commands": self.stats.clipped_commands,
            "attitude_wrapped": self.stats.attitude_wrapped,
            "countdown": {**self.countdown.summary(self.period_s),
                          # Its measurements draw from the sensors' noise: from T-0 a run with a
                          # countdown then measures other samples than one without.
                          "sensor_samples_drawn": self.scenario.sensors.enabled}
            if self.countdown_periods else None,
            "link": self.link.counters.as_dict(),
            "faults": self.link.fault_counters,
            "warnings": self.warnings(),
            "flags": self.flags(p99),
        }

    def flags(self, latency_p99_us: float | None) -> list[str]:
        """What a reader of this run's figures must know; the exit status does not change."""
        out = failsafe_flags(self.failsafe.steps, self.stats.steps)
        if self.config.mode == "realtime":
            out += timing_flags(self._pacer.stats.misses, self.stats.steps, latency_p99_us, self.period_s * 1e6)
            if self.stats.behind_windows:
                out.append(f"flown behind its clock in {self.stats.behind_windows} of {self.stats.windows} "
                           f"status windows ({self.config.status_period_s:g} s each)")
        if self.recorder is not None:
            out += recorder_flags(self.recorder.backlog_max_bytes)
        out += wrap_flags(self.link.transport, self.stats.attitude_wrapped)
        cd = self.countdown
        if cd.periods and cd.answered < cd.periods:
            out.append(f"the autopilot answered {cd.answered} of the countdown's {cd.periods} states: "
                       "the loop was not warm at T-0")
        return out

    def warnings(self) -> list[str]:
        """What makes this run unfit to judge the autopilot by; the CLI exits non-zero on any."""
        out = []
        steps = self.stats.steps
        if steps and not self.stats.latency_ns:
            c = self.link.counters
            out.append(f"the loop never closed: no command answered any of {steps} states "
                       f"(received {c.received_total}, rejected {dict(c.rejected) or 0})")
        if steps and self.failsafe.steps > FAILSAFE_WARN_SHARE * steps:
            out.append(f"{self.failsafe.steps} of {steps} steps "
                       f"({100 * self.failsafe.steps / steps:.0f} %) flown in failsafe")
        if self.recorder is not None and self.recorder.failed:
            out.append(f"recording failed: {self.recorder.failed}")
        if self.recorder is not None and self.recorder.dropped:
            out.append(f"recorder fell behind: {self.recorder.dropped} records dropped")
        return out
