"""The link interface: one small base class, adapters that only speak their wire.

Like python-can's BusABC, `send` and `recv` are concrete here: the base owns the
clock (time.monotonic_ns, shared by all processes on a host), counters, value
checks, rejection accounting, the record of sent states that command echoes are
resolved against, the recording tap and fault injection (protocols/faults.py). An
adapter implements five methods:

    _encode(message) -> list[bytes]             the raw units that carry a message
    _write(raw)                                 put one unit on the wire
    _read(timeout_s) -> bytes | None            one raw unit from the wire (or None)
    _decode(raw) -> list[Message | Rejection | Ignored]   what that unit completes, or why not
    _close()

A lockstep peer answers within tens of microseconds, and on many machines (this one's VM:
about 50 us a hop) waking a process blocked in a wait costs more than that. So `recv` can
poll the wire for `spin_s` before it blocks (`_read(0.0)`, yielding the core between polls
to whatever else wants it); 0, the default, blocks at once. A window that runs out with
nothing come (or a wait that ends inside its window) says the peer is slower than polling pays
for (a loaded machine, a slow peer): the next SPIN_BACKOFF_WAITS waits block at once, so a busy
machine's cores go to its work. A receive that does not wait (timeout 0) neither polls past
its one read nor counts as one of those waits.
"""

from __future__ import annotations

import os
import time
from abc import ABC, abstractmethod
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType

from protocols.faults import FaultPath, paths_for
from protocols.messages import Message, Node, SwingCommand, VehicleState
from protocols.validate import rejection_reason

SPIN_BACKOFF_WAITS = 32
# The window each end of a lockstep loop polls for the other's message (plant_server/server.py,
# autopilot/node.py). An answer took 30-100 us here, and a blocked wait woken by it about 50 us
# more (this VM); but the recorder's time slices outlast a short window, and a window that runs
# out makes the next waits block: recording, 500 us windows ran 5.0-5.4x real time, 200-300 us
# ones 4.0-4.4x.
LOCKSTEP_SPIN_S = 500e-6


@dataclass(frozen=True, slots=True)
class Rejection:
    """A unit (or message) refused on receive: counted, recorded, never acted on."""

    reason: str
    detail: str = ""


@dataclass(frozen=True, slots=True)
class Ignored:
    """A valid unit this rig has no use for (a display message, another tool's traffic)."""

    kind: str


@dataclass(frozen=True, slots=True)
class Received:
    message: Message
    rx_time_ns: int
    raw: bytes


@dataclass(frozen=True, slots=True)
class WireRecord:
    """What the recording tap sees: raw units as they crossed the wire, and their meaning."""

    direction: str  # "tx" or "rx"
    time_ns: int
    transport: str
    units: tuple[bytes, ...]
    decoded: tuple[Message | Rejection | Ignored, ...]


Tap = Callable[[WireRecord], None]


@dataclass
class LinkCounters:
    sent: Counter[str] = field(default_factory=Counter)  # by message type
    received: Counter[str] = field(default_factory=Counter)  # by message type, accepted only
    rejected: Counter[str] = field(default_factory=Counter)  # by reason
    ignored: Counter[str] = field(default_factory=Counter)  # by kind
    tx_units: int = 0
    rx_units: int = 0
    polls_run_out: int = 0  # polling windows that ran out with nothing come (module docstring)
    # Integrity events per peer that are not rejections: "lost", "out_of_order", ...
    peers: dict[str, Counter[str]] = field(default_factory=dict)

    @property
    def sent_total(self) -> int:
        return sum(self.sent.values())

    @property
    def received_total(self) -> int:
        return sum(self.received.values())

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def peer_event(self, peer: str, event: str, n: int = 1) -> None:
        self.peers.setdefault(peer, Counter())[event] += n

    def take_peer_events(self, events: list[tuple[str, str, int]]) -> None:
        """Count a codec's (peer, event, n) list and empty it."""
        for peer, event, n in events:
            self.peer_event(peer, event, n)
        events.clear()

    def as_dict(self) -> dict[str, object]:
        return {
            "sent": dict(self.sent), "received": dict(self.received), "rejected": dict(self.rejected),
            "ignored": dict(self.ignored),
            "tx_units": self.tx_units, "rx_units": self.rx_units, "polls_run_out": self.polls_run_out,
            "peers": {p: dict(c) for p, c in self.peers.items()},
        }


class SentStates:
    """The last `capacity` states this end sent, so a command's echo can be resolved
    to the full (seq, time) of the state it answers, on any transport."""

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity
        self._by_time: OrderedDict[int, int] = OrderedDict()
        self._by_seq: dict[int, int] = {}
        self.last_seq: int | None = None

    def add(self, state: VehicleState) -> None:
        self._by_time[state.sim_time_us] = state.seq
        self._by_seq[state.seq] = state.sim_time_us
        self.last_seq = state.seq
        while len(self._by_time) > self.capacity:
            _, seq = self._by_time.popitem(last=False)
            self._by_seq.pop(seq, None)

    def by_time(self, time_us: int) -> tuple[int, int] | None:
        seq = self._by_time.get(time_us)
        return None if seq is None else (seq, time_us)

    def by_seq_modulo(self, seq_mod: int, modulus: int) -> tuple[int, int] | None:
        """The most recent sent seq congruent to seq_mod."""
        if self.last_seq is None:
            return None
        seq = self.last_seq - ((self.last_seq - seq_mod) % modulus)
        t = self._by_seq.get(seq)
        return None if t is None else (seq, t)


def _give_way() -> None:
    """Between two polls: the core to any other task that wants it (a frame of its own, so
    that `hil bench profile` counts the time as waiting)."""
    os.sched_yield()


class Link(ABC):
    """Send and receive typed messages; see the module docstring for the split of work."""

    transport: str = "abstract"
    # Whether Guidance.from_time_us travels (MAVLink: time_boot_ms). Where it does not (CAN),
    # a guidance applies from the first state after it, so the plant sends a change just
    # before the state it applies from.
    guidance_carries_time: bool = True

    def __init__(self, role: Node | None, tap: Tap | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.role = role  # None: a monitor that only listens (a bus logger)
        self.tap = tap
        self.clock = clock
        self.counters = LinkCounters()
        self.sent_states = SentStates()
        # Set by the plant to its announced full scale: larger deflections are refused.
        self.max_abs_deflection_rad: float | None = None
        # The resolution of a received deflection: a command within one step of full scale
        # is at full scale (CAN quantises toward zero there; MAVLink carries it exactly).
        self.deflection_step_rad = 0.0
        self._pending: deque[Received] = deque()
        self.spin_s = 0.0  # recv polls this long before it blocks (module docstring)
        self._spin_backoff = 0  # receives left that block at once, after a window ran out
        self._closed = False
        self._faults: dict[str, FaultPath] = {}

    def inject_faults(self, specs: list[str] | tuple[str, ...], seed: int = 0) -> None:
        """Apply link-layer faults (see protocols/faults.py) from now on."""
        self._faults = paths_for(specs, seed)

    @property
    def fault_counters(self) -> dict[str, dict[str, int]]:
        return {d: vars(p.counters).copy() for d, p in self._faults.items()}

    def _release_tx(self) -> None:
        path = self._faults.get("tx")
        if path is not None:
            for unit in path.due(time.monotonic_ns()):
                self._write(unit)

    def _wake_ns(self) -> int | None:
        """The next time a held (delayed) unit falls due, if any."""
        dues = [t for p in self._faults.values() if (t := p.next_due_ns()) is not None]
        return min(dues) if dues else None

    # -- adapter interface -------------------------------------------------------------
    @abstractmethod
    def _encode(self, message: Message) -> list[bytes]: ...

    @abstractmethod
    def _write(self, raw: bytes) -> None: ...

    @abstractmethod
    def _read(self, timeout_s: float) -> bytes | None: ...

    @abstractmethod
    def _decode(self, raw: bytes) -> list[Message | Rejection | Ignored]: ...

    def _close(self) -> None:  # noqa: B027 - optional hook
        pass

    # -- concrete API ------------------------------------------------------------------
    def announce(self, full_scale_rad: float, rate_hz: float) -> None:
        """Plant side: the swing full scale and loop rate this end announces and enforces."""
        self.max_abs_deflection_rad = full_scale_rad

    def send(self, message: Message) -> int:
        """Encode and send; returns the send time (monotonic ns) that latency is measured from:
        when the encoded units go to the wire, as the floor's ping-pong measures its own."""
        if isinstance(message, VehicleState):
            self.sent_states.add(message)
        units = self._encode(message)
        t_ns = self.clock()
        path = self._faults.get("tx")
        if path is None:
            for raw in units:
                self._write(raw)
        else:
            for raw in units:
                path.push(raw, t_ns)
            self._release_tx()
        self.counters.sent[type(message).__name__] += 1
        self.counters.tx_units += len(units)
        if self.tap is not None:
            self.tap(WireRecord("tx", t_ns, self.transport, tuple(units), (message,)))
        return t_ns

    def recv(self, timeout_s: float | None = 0.0) -> Received | None:
        """The next accepted message, waiting up to timeout_s (None: forever).

        Rejected units are counted and tapped here and never returned.
        """
        if self._pending:
            return self._pending.popleft()
        now = time.monotonic()
        deadline = None if timeout_s is None else now + timeout_s
        waits = timeout_s is None or timeout_s > 0.0
        polls = waits and self.spin_s > 0.0 and not self._spin_backoff
        if waits and self._spin_backoff:
            self._spin_backoff -= 1
        spin_until = now + self.spin_s if polls else now
        rx_faults = self._faults.get("rx")
        while True:
            now = time.monotonic()
            remaining = 3600.0 if deadline is None else max(0.0, deadline - now)
            if self._faults:
                self._release_tx()
                wake = self._wake_ns()
                if wake is not None:
                    remaining = min(remaining, max(0.0, (wake - time.monotonic_ns()) / 1e9))
            spinning = remaining > 0.0 and now < spin_until
            if polls and now >= spin_until:
                polls = False
                self._polls_ran_out()
            raw = self._read(0.0 if spinning else remaining)
            if rx_faults is None:
                if raw is not None:
                    self._accept(raw, self.clock())
            else:
                if raw is not None:
                    rx_faults.push(raw, time.monotonic_ns())
                for unit in rx_faults.due(time.monotonic_ns()):
                    self._accept(unit, self.clock())  # received when the faulty path delivers it
            if self._pending:
                return self._pending.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                if polls:  # the wait ended inside its window, nothing come
                    self._polls_ran_out()
                return None
            if spinning and raw is None:
                _give_way()

    def _polls_ran_out(self) -> None:
        self._spin_backoff = SPIN_BACKOFF_WAITS
        self.counters.polls_run_out += 1

    def _accept(self, raw: bytes, rx_ns: int) -> None:
        self.counters.rx_units += 1
        try:
            items = self._decode(raw)
        except Exception as exc:  # a decoder bug must not take the process down
            items = [Rejection("decoder_error", f"{type(exc).__name__}: {exc}")]
        checked: list[Message | Rejection | Ignored] = []
        for item in items:
            if isinstance(item, Ignored):
                self.counters.ignored[item.kind] += 1
                checked.append(item)
                continue
            if not isinstance(item, Rejection):
                try:
                    reason = rejection_reason(item, self.max_abs_deflection_rad)
                except (TypeError, ValueError, OverflowError):  # a decoder let a mistyped field through
                    reason = "malformed"
                if reason is None and isinstance(item, SwingCommand) and self.role is not Node.AUTOPILOT \
                        and self.sent_states.by_time(item.state_time_us) is None:
                    reason = "unknown_state_echo"  # answers no state sent (or, monitoring, seen) recently
                if reason is not None:
                    item = Rejection(reason, repr(item))
            checked.append(item)
            if isinstance(item, Rejection):
                self.counters.rejected[item.reason] += 1
            else:
                self.counters.received[type(item).__name__] += 1
                if self.role is None and isinstance(item, VehicleState):
                    self.sent_states.add(item)  # a monitor resolves echoes against what it saw
                self._pending.append(Received(item, rx_ns, raw))
        if self.tap is not None:
            self.tap(WireRecord("rx", rx_ns, self.transport, (raw,), tuple(checked)))

    def unbound_report(self) -> str:
        """What this end heard from would-be peers and refused (for a "no peer" message)."""
        return ""

    def resolve_echo(self, seq: int | None, time_us: int | None,
                     seq_modulus: int | None = None) -> tuple[int, int] | None:
        """Full (seq, time_us) of a sent state from whatever the wire carried of it."""
        if time_us is not None:
            return self.sent_states.by_time(time_us)
        if seq is not None and seq_modulus is not None:
            return self.sent_states.by_seq_modulo(seq, seq_modulus)
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

