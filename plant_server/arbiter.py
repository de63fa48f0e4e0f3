"""Which commands act in a period, and what becomes of the rest: the plant server's command
arbiter, apart from its sockets and clocks (plant_server/server.py receives, paces and records;
this decides, docs/command-timing.md says why).

- A command answering an older state than one already latched (or the same one again) is late:
  discarded, never applied (`answers_an_older_state`).
- Lockstep: the command answering state k acts in period k, at the scenario's modelled delay
  (default none); one that a newer command would act before is late (`overtaken`); one that
  comes once its period was flown without it (the timeout passed) is late (`after_its_period`).
- Realtime, `arrival` (the default): each command acts at its receive time, in the period it
  lands in (of two received at one instant, the newer: the other `overtaken`); `deadline`: the
  newest latched one acts over the whole period. A countdown's answer never acts.
- In a period flown in failsafe, what is queued or arrives in it answers states the watchdog gave
  up on: late (`dropped_by_failsafe`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Generic, Protocol, TypeVar

from plant_server.command_timing import ArrivalQueue, CommandDelay, ModelledTiming


@dataclass
class LateCommands:
    """Commands that never acted because they came too late, by why."""

    answers_an_older_state: int = 0  # it arrived answering an older state than one already applied
    overtaken: int = 0  # a newer command would have acted before (or with) it
    dropped_by_failsafe: int = 0  # still queued, or just arrived, when a period was flown in failsafe
    after_its_period: int = 0  # lockstep: its state's period was flown without it (the timeout passed)

    @property
    def total(self) -> int:
        return sum(getattr(self, f.name) for f in fields(self))

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Answer(Protocol):
    @property
    def state_seq(self) -> int: ...


C = TypeVar("C", bound=Answer)  # a received command: the wire's SwingCommand


class CommandArbiter(Generic[C]):
    def __init__(self, mode: str, command_timing: str, delay: CommandDelay, period_s: float) -> None:
        self.command_timing = command_timing
        self.latched: C | None = None  # the newest command received in time
        self.late = LateCommands()
        self._arrivals: ArrivalQueue[C] = ArrivalQueue()  # realtime, arrival rule: in monotonic ns
        self._timing: ModelledTiming[C] | None = \
            ModelledTiming(delay, period_s) if delay.active and mode == "lockstep" else None

    @property
    def latched_seq(self) -> int | None:
        return None if self.latched is None else self.latched.state_seq

    def receive(self, command: C, rx_ns: int, queue: bool) -> bool:
        """Latch a received command (and, `queue`, hold it for the realtime arrival rule at its
        receive time); False, and counted late, where it answers no newer state than the latched one."""
        seq = command.state_seq
        latched = self.latched_seq
        if latched is not None and seq <= latched:
            self.late.answers_an_older_state += 1
            return False
        self.latched = command
        if queue:
            self.late.overtaken += self._arrivals.add(rx_ns, seq, command)
        return True

    def flown_without(self, k: int, command: C) -> None:
        """Lockstep, waiting on state k's answer, `command` came instead: counted late if it answers
        an earlier flight state, whose period was flown without it (the timeout passed)."""
        if 0 <= command.state_seq < k:
            self.late.after_its_period += 1

    def age(self, k: int) -> int:
        """Periods from the newest latched command's state to state k. Until the first command the
        run's start stands for one (answering "state -1"): a first answer that needs a period or two
        is the autopilot starting, not a stale link."""
        latched = self.latched_seq
        return k + 1 if latched is None else k - latched

    def lockstep(self, k: int, command: C) -> list[tuple[float, C]]:
        """(offset_s, command) of each command acting in period k, the one answering state k in."""
        if self._timing is None:
            return [(0.0, command)]
        self.late.overtaken += self._timing.answer(k, command)
        return [(a.offset_s, a.command) for a in self._timing.due(k)]

    def realtime(self, start_ns: int, end_ns: int, fresh: bool = True) -> list[tuple[float, C]]:
        """(offset_s, command) of each command acting in the period [start_ns, end_ns) of the
        monotonic clock (every arrival before end_ns is taken, whatever then acts); none in a
        period the watchdog flies in failsafe (`fresh` False), whose arrivals are late."""
        due = self._arrivals.take(start_ns, end_ns)
        if not fresh:
            self.late.dropped_by_failsafe += len(due)
            return []
        latched = self.latched
        if latched is None or latched.state_seq < 0:
            return []  # nothing commanded yet (a countdown answer never acts): at rest
        if self.command_timing == "deadline":
            return [(0.0, latched)]
        return [(a.offset_ns / 1e9, a.command) for a in due]

    def in_failsafe(self) -> None:
        """A period flown in failsafe: drop what is queued (late)."""
        if self._timing is not None:
            self.late.dropped_by_failsafe += self._timing.drop_pending()
