"""Fault injection in the link layer, on either side and either direction.

A fault spec is `DIRECTION:KIND=VALUE`, DIRECTION `tx` (units this end sends) or `rx`
(units this end receives, before decoding: the faults of the path towards it):

  drop=P             lose each unit with probability P
  delay=D            hold each unit D seconds (e.g. 2ms, 0.002)
  delay=D+-J         ... D plus a uniform random J either way
  duplicate=P        deliver a unit twice with probability P
  reorder=P          swap a unit with the next one with probability P
  corrupt=P          flip one random bit of a unit with probability P
  stall=T@S          silence: lose every unit from S seconds after the first one for T seconds

Randomness comes from one seeded generator per link, so a fault run is repeatable.
"""

from __future__ import annotations

import heapq
import random
import re
from dataclasses import dataclass, field

KINDS = ("drop", "delay", "duplicate", "reorder", "corrupt", "stall")
_DURATION = re.compile(r"^((?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:e-?[0-9]+)?)(us|ms|s)?$")
_SCALE = {"us": 1e-6, "ms": 1e-3, "s": 1.0, None: 1.0}


class FaultSpecError(ValueError):
    pass


def _duration_s(text: str, spec: str) -> float:
    m = _DURATION.match(text.strip())
    if not m:
        raise FaultSpecError(f"{spec}: {text!r} is not a duration (e.g. 2ms, 0.5s, 150us)")
    return float(m.group(1)) * _SCALE[m.group(2)]


def _probability(text: str, spec: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise FaultSpecError(f"{spec}: {text!r} is not a probability") from None
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"{spec}: probability must be within [0, 1], got {p}")
    return p


@dataclass(frozen=True)
class Fault:
    direction: str
    kind: str
    probability: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    stall_s: float = 0.0
    stall_after_s: float = 0.0

    @classmethod
    def parse(cls, spec: str) -> Fault:
        direction, sep, rest = spec.partition(":")
        kind, sep2, value = rest.partition("=")
        if not sep or not sep2 or direction not in ("tx", "rx") or kind not in KINDS:
            raise FaultSpecError(f"{spec!r}: expected DIRECTION:KIND=VALUE with DIRECTION tx or rx and KIND one of "
                                 f"{', '.join(KINDS)}")
        if kind == "delay":
            base, _, jitter = value.partition("+-")
            return cls(direction, kind, delay_s=_duration_s(base, spec),
                       jitter_s=_duration_s(jitter, spec) if jitter else 0.0)
        if kind == "stall":
            length, at, start = value.partition("@")
            return cls(direction, kind, stall_s=_duration_s(length, spec),
                       stall_after_s=_duration_s(start, spec) if at else 0.0)
        return cls(direction, kind, probability=_probability(value, spec))

    def __str__(self) -> str:
        if self.kind == "delay":
            return f"{self.direction}:delay={self.delay_s:g}" + (f"+-{self.jitter_s:g}" if self.jitter_s else "")
        if self.kind == "stall":
            return f"{self.direction}:stall={self.stall_s:g}@{self.stall_after_s:g}"
        return f"{self.direction}:{self.kind}={self.probability:g}"


@dataclass
class FaultCounters:
    dropped: int = 0
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    stalled: int = 0


@dataclass
class FaultPath:
    """The faults of one direction of one link: units in, (due time, unit) out."""

    faults: list[Fault]
    rng: random.Random
    counters: FaultCounters = field(default_factory=FaultCounters)
    _first_ns: int | None = None
    _held: list[tuple[int, int, bytes]] = field(default_factory=list)  # heap: (due_ns, order, unit)
    _order: int = 0
    _swap: bytes | None = None

    def _schedule(self, due_ns: int, unit: bytes) -> None:
        self._order += 1
        heapq.heappush(self._held, (due_ns, self._order, unit))

    def push(self, unit: bytes, now_ns: int) -> None:
        """Take a unit; what survives the faults becomes due (possibly later) via `due`."""
        if self._first_ns is None:
            self._first_ns = now_ns
        delay_ns = 0
        copies = 1
        for f in self.faults:
            if f.kind == "stall":
                start = self._first_ns + f.stall_after_s * 1e9
                if start <= now_ns < start + f.stall_s * 1e9:
                    self.counters.stalled += 1
                    return
            elif f.kind == "drop" and self.rng.random() < f.probability:
                self.counters.dropped += 1
                return
            elif f.kind == "corrupt" and self.rng.random() < f.probability and unit:
                bit = self.rng.randrange(len(unit) * 8)
                b = bytearray(unit)
                b[bit // 8] ^= 1 << (bit % 8)
                unit = bytes(b)
                self.counters.corrupted += 1
            elif f.kind == "duplicate" and self.rng.random() < f.probability:
                copies = 2
                self.counters.duplicated += 1
            elif f.kind == "delay":
                d = f.delay_s + (self.rng.uniform(-f.jitter_s, f.jitter_s) if f.jitter_s else 0.0)
                delay_ns += max(0, round(d * 1e9))
                self.counters.delayed += 1
        reorder = next((f for f in self.faults if f.kind == "reorder"), None)
        if reorder is not None:
            if self._swap is not None:
                held, self._swap = self._swap, None
                for _ in range(copies):
                    self._schedule(now_ns + delay_ns, unit)
                self._schedule(now_ns + delay_ns, held)  # the held unit goes after the next one
                return
            if self.rng.random() < reorder.probability:
                self._swap = unit
                self.counters.reordered += 1
                return
        for _ in range(copies):
            self._schedule(now_ns + delay_ns, unit)

    def next_due_ns(self) -> int | None:
        return self._held[0][0] if self._held else None

    def due(self, now_ns: int) -> list[bytes]:
        out = []
        while self._held and self._held[0][0] <= now_ns:
            out.append(heapq.heappop(self._held)[2])
        return out


def paths_for(specs: list[str] | tuple[str, ...], seed: int = 0) -> dict[str, FaultPath]:
    faults = [Fault.parse(s) for s in specs]
    rng = random.Random(seed)
    return {d: FaultPath([f for f in faults if f.direction == d], random.Random(rng.random()))
            for d in ("tx", "rx") if any(f.direction == d for f in faults)}
