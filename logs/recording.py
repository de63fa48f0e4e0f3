"""Reading a rig recording back into arrays: the one place that knows the topic layout.

Streams: messages are decoded in batches straight into column arrays, so memory holds
the arrays a review needs, not the file. Works on complete files (summary and index)
and on files cut short (SIGKILL, power loss), which are read front to back up to the
last complete record, with `warnings` saying what is missing.
"""

from __future__ import annotations

import json
import struct
from array import array
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader

from logs import json_codec
from logs.topics import (
    COMMAND_RX_TOPIC,
    EVENT_TOPIC,
    RAW_RX_TOPIC,
    STATE_TX_TOPIC,
    STEP_TOPIC,
    TRUE_STATE_TOPIC,
    decoded_topic,
)
from protocols.can_codec import ALIVE_COUNTER_MASK, CAN_ID_MASK
from protocols.can_codec import counter_fields as can_counter_fields
from protocols.mavlink_codec import sequence_fields as mavlink_sequence_fields

MCAP_MAGIC = b"\x89MCAP0\r\n"
# The plant's view; a bus logger (`hil record`) receives everything, so its states,
# guidance and commands are all on /rx/.
STATE_TOPICS = (STATE_TX_TOPIC, decoded_topic("rx", "VehicleState"))
COMMAND_TOPIC = COMMAND_RX_TOPIC
GUIDANCE_TOPICS = (decoded_topic("tx", "Guidance"), decoded_topic("rx", "Guidance"))
BATCH = 20_000

STATE_FIELDS = ("seq", "sim_time_us", "phi_rad", "psi_rad", "theta_rad", "w_x_rad_s", "w_y_rad_s", "w_z_rad_s",
                "flags")
COMMAND_FIELDS = ("state_seq", "state_time_us", "delta_theta_rad", "delta_psi_rad", "delta_phi_rad",
                  "compute_time_us", "flags")
LIMIT_FIELDS = tuple(f"{kind}_{ch}" for kind in ("rate_limited", "position_limited", "saturated")
                     for ch in ("pitch", "yaw", "roll"))
# The step columns a read recording holds (from /plant/step documents; not logs.schemas.STEP_FIELDS).
STEP_COLUMNS = ("seq", "sim_time_us", "delta_theta_rad", "delta_psi_rad", "delta_phi_rad", "failsafe", "saturated",
               "late_ns", "command_seq", *LIMIT_FIELDS)
# One row per command that took effect; command_seq and delay_ns -1 for a failsafe command.
ACTUATION_FIELDS = ("step_seq", "offset_ns", "command_seq", "delay_ns")
_INT_FIELDS = {"seq", "sim_time_us", "state_seq", "state_time_us", "compute_time_us", "flags", "failsafe",
               "saturated", "late_ns", "command_seq", *LIMIT_FIELDS}


class NotARecording(ValueError):
    """The file cannot be read as an MCAP file at all."""


class _Columns:
    """JSON documents in, typed column arrays out, a batch at a time.

    A document that does not parse, lacks a field or holds a value of the wrong type is
    dropped with its time and counted in `rejected`; the rest of the batch is kept.
    """

    def __init__(self, fields: tuple[str, ...], time_name: str) -> None:
        self.fields = fields
        self.time_name = time_name
        self.cols = {f: array("q" if f in _INT_FIELDS else "d") for f in fields}
        self.times = array("q")
        self.rejected = 0
        self._pending: list[bytes] = []
        self._pending_times: list[int] = []

    def add(self, data: bytes, log_time: int) -> None:
        self._pending.append(data)
        self._pending_times.append(log_time)
        if len(self._pending) >= BATCH:
            self.flush()

    def _rows(self, docs: list[dict[str, Any]]) -> Iterator[tuple[str, Any]]:
        return zip(self.fields, zip(*map(itemgetter(*self.fields), docs)))

    def _extend(self, docs: list[Any]) -> None:
        """Append a batch, all or nothing (typed arrays refuse a wrong type before changing)."""
        columns = list(self._rows(docs))
        typed = [(self.cols[f], array(self.cols[f].typecode, values)) for f, values in columns]
        for col, values in typed:
            col.extend(values)

    def flush(self) -> None:
        if not self._pending:
            return
        pending, times = self._pending, self._pending_times
        self._pending, self._pending_times = [], []
        try:
            self._extend(json_codec.loads(b"[" + b",".join(pending) + b"]"))  # one parse per batch: 2x faster
            self.times.extend(times)
            return
        except (ValueError, KeyError, TypeError, IndexError, OverflowError):
            pass
        for data, t in zip(pending, times):  # a bad document in the batch: one at a time
            try:
                doc = json_codec.loads(data)
                if not isinstance(doc, dict):
                    raise TypeError("not an object")
                self._extend([doc])
            except (ValueError, KeyError, TypeError, IndexError, OverflowError):
                self.rejected += 1
                continue
            self.times.append(t)

    def arrays(self) -> dict[str, np.ndarray]:
        self.flush()
        # Views on the arrays (no copy): the arrays are final once read, and a copy would
        # double the peak memory of a long review.
        out = {f: np.frombuffer(a, dtype=np.int64 if a.typecode == "q" else np.float64)
               for f, a in self.cols.items()}
        out[self.time_name] = np.frombuffer(self.times, dtype=np.int64)
        return out


class _StepColumns(_Columns):
    """Step documents, and beside them one row per actuation (a step holds any number)."""

    def __init__(self, fields: tuple[str, ...], time_name: str) -> None:
        super().__init__(fields, time_name)
        self.actuations = {f: array("q") for f in ACTUATION_FIELDS}

    def _extend(self, docs: list[Any]) -> None:
        rows: list[tuple[int, int, int, int]] = []
        for d in docs:
            for a in d.get("actuations") or ():  # recordings from before command timing lack them
                offset, state_seq, delay = a
                rows.append((d["seq"], offset, -1 if state_seq is None else state_seq, -1 if delay is None else delay))
        typed = [array("q", col) for col in zip(*rows)] if rows else []
        super()._extend(docs)
        for name, col in zip(ACTUATION_FIELDS, typed):
            self.actuations[name].extend(col)

    def actuation_arrays(self) -> dict[str, np.ndarray]:
        self.flush()
        return {f: np.frombuffer(a, dtype=np.int64) for f, a in self.actuations.items()}

    def _rows(self, docs: list[dict[str, Any]]) -> Iterator[tuple[str, list[Any]]]:
        applied = [d["applied_rad"] for d in docs]
        if any(len(a) != 3 for a in applied):
            raise ValueError("applied_rad is not three deflections")
        for i, f in enumerate(("delta_theta_rad", "delta_psi_rad", "delta_phi_rad")):
            yield f, [a[i] for a in applied]
        for f in ("seq", "sim_time_us"):
            yield f, [d[f] for d in docs]
        yield "failsafe", [int(d["failsafe"]) for d in docs]
        yield "saturated", [int(d["saturated"]) for d in docs]
        yield "late_ns", [-1 if d.get("late_ns") is None else d["late_ns"] for d in docs]
        yield "command_seq", [-1 if d.get("command_seq") is None else d["command_seq"] for d in docs]
        # Older recordings lack some: no limit acted (0), saturation not recorded (-1).
        for kind, key, absent in (("rate_limited", "rate_limited", 0), ("position_limited", "position_limited", 0),
                                  ("saturated", "saturated_channels", -1)):
            flags = [d.get(key) or (absent,) * 3 for d in docs]
            if any(len(f) != 3 for f in flags):
                raise ValueError(f"{kind} is not three flags")
            for i, ch in enumerate(("pitch", "yaw", "roll")):
                yield f"{kind}_{ch}", [int(f[i]) for f in flags]


@dataclass
class SequenceStats:
    """Gaps, duplicates and reorderings in a sender's wire sequence numbers."""

    received: int = 0
    lost: int = 0
    duplicated: int = 0
    out_of_order: int = 0


@dataclass
class Countdown:
    """The exchanges before T-0, seq and times counted from T-0 (negative)."""

    periods: int
    rate_hz: float
    states: dict[str, np.ndarray]
    commands: dict[str, np.ndarray]


@dataclass
class RunData:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: Counter[str] = field(default_factory=Counter)
    encodings: dict[str, str] = field(default_factory=dict)
    states: dict[str, np.ndarray] = field(default_factory=dict)  # STATE_FIELDS + tx_ns
    commands: dict[str, np.ndarray] = field(default_factory=dict)  # COMMAND_FIELDS + rx_ns
    steps: dict[str, np.ndarray] = field(default_factory=dict)  # STEP_COLUMNS + log_time
    actuations: dict[str, np.ndarray] = field(default_factory=dict)  # ACTUATION_FIELDS: when each command acted
    true_states: dict[str, np.ndarray] = field(default_factory=dict)  # STATE_FIELDS + log_time, with a sensor model
    stream_times: dict[str, np.ndarray] = field(default_factory=dict)  # other decoded topics: log times
    guidance: tuple[float, float, float] | None = None  # the last the plant sent (the flight's)
    countdown: Countdown | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    wire_sequence: dict[str, SequenceStats] = field(default_factory=dict)  # per sender, from raw rx units
    rejected_records: Counter[str] = field(default_factory=Counter)  # per topic: documents that did not parse
    complete: bool = True
    warnings: list[str] = field(default_factory=list)

    @property
    def scenario(self) -> dict[str, Any] | None:
        text = self.metadata.get("scenario", {}).get("json")
        try:
            return None if text is None else json.loads(text)
        except json.JSONDecodeError:
            return None

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("run", {})

    @property
    def planned_steps(self) -> int | None:
        try:
            return round(float(self.run["duration_s"]) * float(self.run["rate_hz"]))
        except (KeyError, ValueError):
            return None

    @property
    def is_rig_recording(self) -> bool:
        return any(t in self.topics for t in (*STATE_TOPICS, COMMAND_TOPIC, STEP_TOPIC))

    @property
    def judged_states(self) -> tuple[dict[str, np.ndarray], str]:
        """The states the step metrics are computed on, and which they are: the plant's true
        state where a sensor model made what was sent differ from it."""
        if len(self.true_states.get("seq", ())):
            return self.true_states, "true attitude (/plant/true_state); the autopilot saw measured states"
        return self.states, "sent states (= the true attitude: no sensor model)"


class _Sequences:
    """MAVLink packet sequence numbers (per system/component) and CAN alive counters (per
    frame id) of the received raw units: collected as (sender, value) pairs while reading,
    analysed with numpy at the end."""

    def __init__(self) -> None:
        self.mavlink = bytearray()  # sysid, compid, seq per packet
        self.can = bytearray()  # can_id (4 bytes LE), counter per frame

    def feed(self, encoding: str, unit: bytes) -> None:
        if encoding == "mavlink2":
            fields = mavlink_sequence_fields(unit)
            if fields is not None:
                self.mavlink += fields
        elif encoding == "can_frame":
            fields = can_counter_fields(unit)
            if fields is not None:
                self.can += fields

    @staticmethod
    def _analyse(values: np.ndarray, modulus: int) -> SequenceStats:
        s = SequenceStats(received=int(values.size))
        if values.size < 2:
            return s
        delta = np.diff(values) % modulus
        if np.all((delta >= 1) & (delta <= modulus // 2)):  # the usual case: forward only
            s.lost = int(np.sum(delta - 1))
            return s
        last = int(values[0])
        # Sequential (a small state machine): a late unit must not count as a huge gap.
        for v in values[1:].tolist():
            delta = (v - last) % modulus
            if delta == 0:
                s.duplicated += 1
            elif delta > modulus // 2:
                s.out_of_order += 1
                continue
            else:
                s.lost += delta - 1
            last = v
        return s

    @property
    def stats(self) -> dict[str, SequenceStats]:
        out = {}
        m = np.frombuffer(bytes(self.mavlink), dtype=np.uint8).reshape(-1, 3)
        if len(m):
            sender = m[:, 0].astype(np.int64) * 256 + m[:, 1]
            for key in sorted(set(sender.tolist())):
                sel = sender == key
                out[f"mavlink {key // 256}/{key % 256}"] = self._analyse(m[sel, 2].astype(np.int64), 256)
        c = np.frombuffer(bytes(self.can), dtype=np.uint8).reshape(-1, 5)
        if len(c):
            ids = c[:, :4].copy().view("<u4").ravel() & CAN_ID_MASK
            for can_id in sorted(set(ids.tolist())):
                sel = ids == can_id
                out[f"can 0x{can_id:03x}"] = self._analyse((c[sel, 4] & ALIVE_COUNTER_MASK).astype(np.int64),
                                                            ALIVE_COUNTER_MASK + 1)
        return out


def read_recording(path: str | Path) -> RunData:
    """Read a recording; raises NotARecording if it is not an MCAP file at all."""
    path = Path(path)
    run = RunData(path)
    try:
        f = path.open("rb")
    except OSError as exc:
        raise NotARecording(f"cannot open {path}: {exc.strerror}") from None
    with f:
        head = f.read(len(MCAP_MAGIC))
        if not head:
            raise NotARecording(f"{path} is empty")
        if head != MCAP_MAGIC:
            raise NotARecording(f"{path} is not an MCAP file")
        f.seek(0)
        try:
            summary = make_reader(f).get_summary()
        except (McapError, EOFError, ValueError, OSError, AssertionError):
            summary = None
        f.seek(0)
        if summary is None:
            run.complete = False
            run.warnings.append("recording has no summary or index (cut short?): read front to back")
        # Front to back in both cases: the library's seeking reader decompresses every chunk
        # before it yields a message in file order, which costs memory in proportion to the file.
        _fill(run, f)
    _check(run)
    return run


def _fill(run: RunData, f: Any) -> None:
    """One pass front to back. Each channel gets its handler when its record arrives, so the
    per-message work is a dict look-up and an append (this loop is most of `hil review`)."""
    states = _Columns(STATE_FIELDS, "tx_ns")
    commands = _Columns(COMMAND_FIELDS, "rx_ns")
    steps = _StepColumns(STEP_COLUMNS, "log_time")
    true_states = _Columns(STATE_FIELDS, "log_time")
    others: dict[str, array] = {}
    seqs = _Sequences()
    channels: dict[int, Channel] = {}
    handlers: dict[int, tuple[int, Any]] = {}
    counts: dict[int, int] = {}

    # Handlers by kind, dispatched inline: a Python call per message costs ~0.15 us,
    # which over the millions of messages of an hour is seconds.
    COUNT, RAW, COLUMNS, EVENT, GUIDANCE, TIMES = range(6)

    def handler_for(channel: Channel) -> tuple[int, Any]:
        view = 1 if run.run.get("role") == "bus-logger" else 0  # metadata precedes channels
        topic, encoding = channel.topic, channel.message_encoding
        run.encodings.setdefault(topic, encoding)
        if topic == RAW_RX_TOPIC:
            return RAW, encoding
        if encoding != "json":
            return COUNT, None
        if topic == STATE_TOPICS[view]:
            return COLUMNS, states
        if topic == COMMAND_TOPIC:
            return COLUMNS, commands
        if topic == STEP_TOPIC:
            return COLUMNS, steps
        if topic == TRUE_STATE_TOPIC:
            return COLUMNS, true_states
        if topic == EVENT_TOPIC:
            return EVENT, None
        times = others.setdefault(topic, array("q"))
        return (GUIDANCE if topic == GUIDANCE_TOPICS[view] else TIMES), times

    try:
        for record in _records(f):
            if type(record) is tuple:
                cid, log_time, data = record
                h = handlers.get(cid)
                if h is None:
                    continue  # a message before its channel: not a valid MCAP, skip it
                counts[cid] += 1
                kind, target = h
                if kind == COLUMNS:
                    target.add(data, log_time)
                elif kind == RAW:
                    seqs.feed(target, data)
                elif kind == TIMES:
                    target.append(log_time)
                elif kind == EVENT:
                    event = _document(data)
                    if event is None or not isinstance(event.get("kind"), str):
                        run.rejected_records[EVENT_TOPIC] += 1
                    else:
                        run.events.append({**event, "log_time": log_time})
                elif kind == GUIDANCE:
                    # Every one (2 Hz): with a countdown the first is the initial attitude's.
                    d = _document(data)
                    ref = None if d is None else tuple(d.get(k) for k in ("pitch_rad", "yaw_rad", "roll_rad"))
                    if ref is None or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              for v in ref):
                        run.rejected_records[channels[cid].topic] += 1
                    else:
                        run.guidance = ref  # type: ignore[assignment]
                    target.append(log_time)
            elif isinstance(record, Channel):
                if record.id not in channels:
                    channels[record.id] = record
                    handlers[record.id] = handler_for(record)
                    counts[record.id] = 0
            elif isinstance(record, Metadata):
                run.metadata[record.name] = dict(record.metadata)
    except (McapError, EOFError, ValueError, OSError, AssertionError, struct.error, zstandard.ZstdError) as exc:
        run.complete = False
        run.warnings.append(f"stopped at a damaged or incomplete record ({type(exc).__name__}): "
                            "data after the last complete chunk is lost")
    for cid, n in counts.items():
        if n:
            run.topics[channels[cid].topic] += n
    run.states, run.commands, run.steps = states.arrays(), commands.arrays(), steps.arrays()
    run.true_states = true_states.arrays()
    run.actuations = steps.actuation_arrays()
    for topic, cols in ((STATE_TOPICS[0], states), (COMMAND_TOPIC, commands), (STEP_TOPIC, steps),
                        (TRUE_STATE_TOPIC, true_states)):
        if cols.rejected:
            run.rejected_records[topic] += cols.rejected
    run.stream_times = {t: np.frombuffer(a, dtype=np.int64).copy() for t, a in others.items() if len(a)}
    run.wire_sequence = seqs.stats
    _split_countdown(run)


def _select(cols: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in cols.items()}


def _from_t0(cols: dict[str, np.ndarray], seq_field: str, time_field: str, n: int, rate_hz: float) -> None:
    cols[seq_field] = cols[seq_field] - n
    cols[time_field] = np.round(cols[seq_field] * (1e6 / rate_hz)).astype(np.int64)


def _split_countdown(run: RunData) -> None:
    """The wire counts states from the countdown's first (the run metadata's countdown_periods
    before T-0): the countdown's exchanges go to `run.countdown`, the rest counts from T-0."""
    try:
        n = int(run.run.get("countdown_periods", 0))
        rate_hz = float(run.run["rate_hz"]) if n else 0.0
    except (KeyError, ValueError):
        run.warnings.append("run metadata's countdown_periods or rate_hz does not read: states counted as sent")
        return
    if n <= 0:
        return
    parts = {}
    for name, seq_field, time_field in (("states", "seq", "sim_time_us"), ("commands", "state_seq", "state_time_us"),
                                        ("true_states", "seq", "sim_time_us")):
        cols = getattr(run, name)
        if not len(cols.get(seq_field, ())):
            parts[name] = cols
            continue
        before = cols[seq_field] < n
        parts[name] = _select(cols, before)
        flight = _select(cols, ~before)
        _from_t0(parts[name], seq_field, time_field, n, rate_hz)
        _from_t0(flight, seq_field, time_field, n, rate_hz)
        setattr(run, name, flight)
    run.countdown = Countdown(n, rate_hz, parts["states"], parts["commands"])



_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_data(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame  # the mcap library's own dependency, as zstandard is

        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return bytes(chunk.data)
    raise UnsupportedCompressionError(chunk.compression)


def _records(f: Any) -> Iterator[Any]:
    """The file's records front to back, each message as (channel id, log time, data).

    Chunks come whole from the mcap library's StreamReader and their messages are cut out
    here with struct: the library's per-record parsing is most of its own iteration time
    (`hil bench review`), and a review reads every message. Channels inside a chunk are
    parsed by the library; schemas and unknown records inside one are not needed.
    """
    for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
        kind = type(record)
        if kind is Chunk:
            data = _chunk_data(record)
            pos, end = 0, len(data)
            while pos < end:
                opcode, length = _RECORD_HEAD.unpack_from(data, pos)
                body = pos + _RECORD_HEAD.size
                pos = body + length
                if pos > end:
                    raise EOFError("a record runs past the end of its chunk")
                if opcode == Opcode.MESSAGE:
                    cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, body)
                    yield (cid, log_time, data[body + _MESSAGE_HEAD.size:pos])
                elif opcode == Opcode.CHANNEL:
                    yield Channel.read(ReadDataStream(BytesIO(data[body:pos])))
        elif kind is Message:
            yield (record.channel_id, record.log_time, record.data)
        else:
            yield record


def _document(data: bytes) -> dict[str, Any] | None:
    try:
        doc = json_codec.loads(data)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


def _check(run: RunData) -> None:
    if not run.topics:
        run.warnings.append("recording holds no messages")
    elif not run.is_rig_recording:
        known = ", ".join(sorted(run.topics)[:5])
        run.warnings.append(f"no launch-hil topics (found {known}{'...' if len(run.topics) > 5 else ''}): "
                            "not a rig recording?")
    if run.is_rig_recording and run.scenario is None:
        run.warnings.append("no scenario metadata: the reference comes from the recorded guidance only")
    if len(run.states.get("seq", ())) and run.guidance is None:
        run.warnings.append("no guidance recorded: step metrics need the reference")
    for topic, n in sorted(run.rejected_records.items()):
        run.warnings.append(f"{n} malformed message{'s' if n > 1 else ''} on {topic} skipped (not JSON, "
                            "a field missing or of the wrong type)")
    if run.run.get("role") == "plant-server" and run.is_rig_recording:
        steps = len(run.steps.get("seq", ()))
        planned = run.planned_steps
        end = next((e for e in reversed(run.events) if e.get("kind") == "run_end"), None)
        of = "" if planned is None else f" of {planned} planned"
        if end is None:
            run.warnings.append(f"the run ended early: no stop record from the plant (killed?); "
                                f"{steps}{of} steps recorded")
        elif planned is not None and steps < planned and not str(end.get("detail", "")).startswith("stopped by"):
            # A stop on request (SIGINT/SIGTERM) is a clean end; a failure is not.
            run.warnings.append(f"the run ended early ({end.get('detail', '?')}): {steps}{of} steps")
