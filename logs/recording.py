"""Reading a rig recording back into arrays: the one place that knows the topic layout.

Streams: messages are decoded in batches straight into column arrays, so memory holds
the arrays a review needs, not the file. Works on complete files (summary and index)
and on files cut short (SIGKILL, power loss), which are read front to back up to the
last complete record, with `warnings` saying what is missing.
"""

from __future__ import annotations

import json
from array import array
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

MCAP_MAGIC = b"\x89MCAP0\r\n"
# The plant's view; a bus logger (`hil record`) receives everything, so its states,
# guidance and commands are all on /rx/.
STATE_TOPICS = ("/tx/VehicleState", "/rx/VehicleState")
COMMAND_TOPIC = "/rx/SwingCommand"
GUIDANCE_TOPICS = ("/tx/Guidance", "/rx/Guidance")
STEP_TOPIC = "/plant/step"
EVENT_TOPIC = "/events"
RAW_RX_TOPIC = "/raw/rx"
BATCH = 20_000

STATE_FIELDS = ("seq", "sim_time_us", "phi_rad", "psi_rad", "theta_rad", "w_x_rad_s", "w_y_rad_s", "w_z_rad_s",
                "flags")
COMMAND_FIELDS = ("state_seq", "state_time_us", "delta_theta_rad", "delta_psi_rad", "delta_phi_rad",
                  "compute_time_us", "flags")
STEP_FIELDS = ("seq", "sim_time_us", "delta_theta_rad", "delta_psi_rad", "delta_phi_rad", "failsafe", "saturated",
               "late_ns")
_INT_FIELDS = {"seq", "sim_time_us", "state_seq", "state_time_us", "compute_time_us", "flags", "failsafe",
               "saturated", "late_ns"}


class NotARecording(ValueError):
    """The file cannot be read as an MCAP file at all."""


class _Columns:
    """JSON documents in, typed column arrays out, a batch at a time."""

    def __init__(self, fields: tuple[str, ...], time_name: str) -> None:
        self.fields = fields
        self.time_name = time_name
        self.cols = {f: array("q" if f in _INT_FIELDS else "d") for f in fields}
        self.times = array("q")
        self._pending: list[bytes] = []

    def add(self, data: bytes, log_time: int) -> None:
        self._pending.append(data)
        self.times.append(log_time)
        if len(self._pending) >= BATCH:
            self.flush()

    def _rows(self, docs: list[dict[str, Any]]) -> Iterator[tuple[str, list[Any]]]:
        for f in self.fields:
            yield f, [d[f] for d in docs]

    def flush(self) -> None:
        if not self._pending:
            return
        docs = json.loads(b"[" + b",".join(self._pending) + b"]")  # one parse per batch: 2x faster
        self._pending.clear()
        for f, values in self._rows(docs):
            self.cols[f].extend(values)

    def arrays(self) -> dict[str, np.ndarray]:
        self.flush()
        out = {f: np.frombuffer(a, dtype=np.int64 if a.typecode == "q" else np.float64).copy()
               for f, a in self.cols.items()}
        out[self.time_name] = np.frombuffer(self.times, dtype=np.int64).copy()
        return out


class _StepColumns(_Columns):
    def _rows(self, docs: list[dict[str, Any]]) -> Iterator[tuple[str, list[Any]]]:
        applied = [d["applied_rad"] for d in docs]
        for i, f in enumerate(("delta_theta_rad", "delta_psi_rad", "delta_phi_rad")):
            yield f, [a[i] for a in applied]
        for f in ("seq", "sim_time_us"):
            yield f, [d[f] for d in docs]
        yield "failsafe", [int(d["failsafe"]) for d in docs]
        yield "saturated", [int(d["saturated"]) for d in docs]
        yield "late_ns", [-1 if d.get("late_ns") is None else d["late_ns"] for d in docs]


@dataclass
class SequenceStats:
    """Gaps, duplicates and reorderings in a sender's wire sequence numbers."""

    received: int = 0
    lost: int = 0
    duplicated: int = 0
    out_of_order: int = 0


@dataclass
class RunData:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: Counter[str] = field(default_factory=Counter)
    encodings: dict[str, str] = field(default_factory=dict)
    states: dict[str, np.ndarray] = field(default_factory=dict)  # STATE_FIELDS + tx_ns
    commands: dict[str, np.ndarray] = field(default_factory=dict)  # COMMAND_FIELDS + rx_ns
    steps: dict[str, np.ndarray] = field(default_factory=dict)  # STEP_FIELDS + log_time
    stream_times: dict[str, np.ndarray] = field(default_factory=dict)  # other decoded topics: log times
    guidance: tuple[float, float, float] | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    wire_sequence: dict[str, SequenceStats] = field(default_factory=dict)  # per sender, from raw rx units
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
    def is_rig_recording(self) -> bool:
        return any(t in self.topics for t in (*STATE_TOPICS, COMMAND_TOPIC, STEP_TOPIC))


class _Sequences:
    """Follows MAVLink packet sequence numbers (per system/component) or CAN alive
    counters (per frame id) of received raw units."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.stats: dict[str, SequenceStats] = {}

    def feed(self, encoding: str, unit: bytes) -> None:
        if encoding == "mavlink2" and len(unit) >= 10 and unit[0] == 0xFD:
            key, value, modulus = f"mavlink {unit[5]}/{unit[6]}", unit[4], 256
        elif encoding == "can_frame" and len(unit) == 16:
            key, value, modulus = f"can 0x{int.from_bytes(unit[:4], 'little') & 0x1FFFFFFF:03x}", unit[9] & 0x0F, 16
        else:
            return
        s = self.stats.setdefault(key, SequenceStats())
        s.received += 1
        last = self.last.get(key)
        self.last[key] = value
        if last is None:
            return
        delta = (value - last) % modulus
        if delta == 0:
            s.duplicated += 1
        elif delta > modulus // 2:
            s.out_of_order += 1
            self.last[key] = last
        else:
            s.lost += delta - 1


def _iter_complete(f: Any) -> Iterator[tuple[Channel, Message]]:
    yield from ((c, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False))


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
        if summary is not None:
            for md in make_reader(f).iter_metadata():
                run.metadata[md.name] = dict(md.metadata)
            f.seek(0)
            _fill(run, _iter_complete(f))
        else:
            run.complete = False
            run.warnings.append("recording has no summary or index (cut short?): read front to back")
            _fill(run, _iter_sequential(f, run))
    _check(run)
    return run


def _iter_sequential(f: Any, run: RunData) -> Iterator[tuple[Channel, Message]]:
    channels: dict[int, Channel] = {}
    try:
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                yield channels[record.channel_id], record
            elif isinstance(record, Metadata):
                run.metadata[record.name] = dict(record.metadata)
    except (McapError, EOFError, ValueError, OSError, KeyError, AssertionError) as exc:
        run.warnings.append(f"stopped at a damaged or incomplete record ({type(exc).__name__}): "
                            "data after the last complete chunk is lost")


def _fill(run: RunData, messages: Iterator[tuple[Channel, Message]]) -> None:
    view: int | None = None
    states = _Columns(STATE_FIELDS, "tx_ns")
    commands = _Columns(COMMAND_FIELDS, "rx_ns")
    steps = _StepColumns(STEP_FIELDS, "log_time")
    others: dict[str, array] = {}
    seqs = _Sequences()
    for channel, msg in messages:
        topic = channel.topic
        if view is None:  # metadata comes first in both readers
            view = 1 if run.run.get("role") == "bus-logger" else 0
        run.topics[topic] += 1
        run.encodings.setdefault(topic, channel.message_encoding)
        if topic == RAW_RX_TOPIC:
            seqs.feed(channel.message_encoding, msg.data)
            continue
        if channel.message_encoding != "json":
            continue
        if topic == STATE_TOPICS[view]:
            states.add(msg.data, msg.log_time)
        elif topic == COMMAND_TOPIC:
            commands.add(msg.data, msg.log_time)
        elif topic == STEP_TOPIC:
            steps.add(msg.data, msg.log_time)
        elif topic == EVENT_TOPIC:
            run.events.append({"log_time": msg.log_time, **json.loads(msg.data)})
        else:
            if topic == GUIDANCE_TOPICS[view] and run.guidance is None:
                d = json.loads(msg.data)
                run.guidance = (d["pitch_rad"], d["yaw_rad"], d["roll_rad"])
            others.setdefault(topic, array("q")).append(msg.log_time)
    run.states, run.commands, run.steps = states.arrays(), commands.arrays(), steps.arrays()
    run.stream_times = {t: np.frombuffer(a, dtype=np.int64).copy() for t, a in others.items()}
    run.wire_sequence = seqs.stats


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
