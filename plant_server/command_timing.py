"""When a command takes effect: its arrival instant, or a modelled delay.

A command acts on the vehicle when it arrives, never from the instant of the state it
answers: a period is flown piecewise around each arrival (plant_server/plant.py,
`Plant.step_timed`). In realtime the arrival is the plant's receive time; in lockstep, in
`hil simulate` and in the batch engine it is modelled, per the scenario's [run] keys:

  command_delay_s         the command answering state k acts at k T + delay (may exceed a period)
  command_delay_jitter_s  plus a uniform draw within +/- jitter (as the faults' delay=D+-J)
  command_delay_seed      the draws' seed

A command that would act after a newer one is discarded as late, as the realtime plant
discards a command answering an older state than one already applied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from plant_server.vehicle import Command

COMMAND_TIMINGS = ("arrival", "deadline")  # realtime: act at arrival (default), or over the period after the deadline


@dataclass(frozen=True)
class CommandDelay:
    delay_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.delay_s > 0.0 or self.jitter_s > 0.0

    def problem(self, duration_s: float) -> tuple[str, str] | None:
        """(key, what is wrong) for a delay that cannot be flown, else None."""
        for key, value in (("command_delay_s", self.delay_s), ("command_delay_jitter_s", self.jitter_s)):
            if not np.isfinite(value) or value < 0.0:
                return key, f"must be a finite number >= 0, got {value}"
            if value > duration_s:
                return key, f"{value:g} s is more than the run's duration ({duration_s:g} s)"
        if self.jitter_s > self.delay_s:
            return "command_delay_jitter_s", (f"jitter {self.jitter_s:g} s is larger than the delay "
                                              f"{self.delay_s:g} s (a command cannot act before its state)")
        return None


class DelayDraws:
    """The modelled delay of each command in turn (one draw per command when jittered)."""

    def __init__(self, delay: CommandDelay) -> None:
        self.delay_s, self.jitter_s = delay.delay_s, delay.jitter_s
        self._rng = np.random.default_rng(delay.seed) if delay.jitter_s > 0.0 else None

    def next_s(self) -> float:
        if self._rng is None:
            return self.delay_s
        return self.delay_s + float(self._rng.uniform(-self.jitter_s, self.jitter_s))


P = TypeVar("P")  # what a queue carries: a command, or the message it came in
T = TypeVar("T", int, float)  # its instants: seconds (float) or monotonic nanoseconds (int)


@dataclass(frozen=True)
class Actuation(Generic[P]):
    """A command taking effect `offset_s` into a period; `state_seq` None: a failsafe command."""

    offset_s: float
    command: P
    state_seq: int | None


class _InstantQueue(Generic[T, P]):
    """Items waiting for their instants, ascending; a newer item makes every one queued at or
    after its instant late (it would act after a newer command)."""

    def __init__(self) -> None:
        self._pending: list[tuple[T, int | None, P]] = []  # ascending in time and in seq

    def add(self, at: T, state_seq: int | None, item: P) -> int:
        """Queue an item; returns how many older pending ones it makes late (discarded)."""
        pending = self._pending
        keep = 0
        while keep < len(pending) and pending[keep][0] < at:
            keep += 1
        discarded = len(pending) - keep
        del pending[keep:]
        pending.append((at, state_seq, item))
        return discarded

    def _take(self, end: T) -> list[tuple[T, int | None, P]]:
        pending = self._pending
        n = 0
        while n < len(pending) and pending[n][0] < end:
            n += 1
        due = pending[:n]
        del pending[:n]
        return due

    def clear(self) -> int:
        n = len(self._pending)
        self._pending.clear()
        return n


class ActuationQueue(_InstantQueue[float, P]):
    """Commands waiting to act at instants of simulated time [s] (the modelled delay)."""

    def take(self, start_s: float, end_s: float) -> list[Actuation[P]]:
        """The commands that act before `end_s`, with their offsets from `start_s`."""
        return [Actuation(max(0.0, t - start_s), c, seq) for t, seq, c in self._take(end_s)]


@dataclass(frozen=True)
class Arrival(Generic[P]):
    """A received command `offset_ns` after the start of the realtime period it acts in."""

    offset_ns: int
    command: P
    state_seq: int | None


class ArrivalQueue(_InstantQueue[int, P]):
    """Realtime, the arrival rule: received commands waiting for the period they act in, at their
    receive times in monotonic ns (integers, so an offset is exact)."""

    def take(self, start_ns: int, end_ns: int) -> list[Arrival[P]]:
        """The commands received before `end_ns`, with their offsets from `start_ns`."""
        return [Arrival(max(0, t - start_ns), c, seq) for t, seq, c in self._take(end_ns)]


class ModelledTiming(Generic[P]):
    """The modelled delay of one loop: the command answering state k acts at k T + its delay."""

    def __init__(self, delay: CommandDelay, period_s: float) -> None:
        self.period_s = period_s
        self._draws = DelayDraws(delay)
        self._queue: ActuationQueue[P] = ActuationQueue()

    def answer(self, k: int, command: P) -> int:
        """The command answering state k has been computed (or received); returns how many
        queued commands it overtakes (late: they would have acted after it)."""
        return self._queue.add(k * self.period_s + self._draws.next_s(), k, command)

    def due(self, k: int) -> list[Actuation[P]]:
        """What acts in period k ([k T, (k + 1) T)), with offsets into it."""
        return self._queue.take(k * self.period_s, (k + 1) * self.period_s)

    def drop_pending(self) -> int:
        """Failsafe: queued commands answer states the watchdog gave up on; returns how many (late)."""
        return self._queue.clear()


def timed(actuations: list[Actuation[Command]]) -> list[tuple[float, Command]]:
    """The (offset_s, command) pairs `Plant.step_timed` takes."""
    return [(a.offset_s, a.command) for a in actuations]


def command_timing_label(delay: CommandDelay, mode: str, realtime_rule: str) -> str:
    """What the run's metadata says about when its commands acted."""
    if mode == "realtime":
        return realtime_rule
    if not delay.active:
        return "modelled: zero delay"
    jitter = f" +- {delay.jitter_s:g} s (seed {delay.seed})" if delay.jitter_s else ""
    return f"modelled: {delay.delay_s:g} s{jitter}"
