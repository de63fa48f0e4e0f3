"""Reading a rig recording back into arrays: the one place that knows the topic layout.

Works on complete files (summary and index) and on files cut short (SIGKILL, power
loss): those are read sequentially up to the last complete record, and `warnings`
says what is missing.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

# The plant's view; a bus logger (`hil record`) receives everything, so its states,
# guidance and commands are all on /rx/.
STATE_TOPICS = ("/tx/VehicleState", "/rx/VehicleState")
COMMAND_TOPIC = "/rx/SwingCommand"
GUIDANCE_TOPICS = ("/tx/Guidance", "/rx/Guidance")
STEP_TOPIC = "/plant/step"
EVENT_TOPIC = "/events"


class NotARecording(ValueError):
    pass


@dataclass
class RunData:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: Counter[str] = field(default_factory=Counter)
    states: dict[str, np.ndarray] = field(default_factory=dict)  # seq, sim_time_us, angles, rates, tx_ns
    commands: dict[str, np.ndarray] = field(default_factory=dict)  # state_seq, deltas, compute_time_us, rx_ns
    steps: dict[str, np.ndarray] = field(default_factory=dict)
    guidance: tuple[float, float, float] | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    complete: bool = True
    warnings: list[str] = field(default_factory=list)

    @property
    def scenario(self) -> dict[str, Any] | None:
        text = self.metadata.get("scenario", {}).get("json")
        return None if text is None else json.loads(text)

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("run", {})


_STATE_FIELDS = ("seq", "sim_time_us", "phi_rad", "psi_rad", "theta_rad", "w_x_rad_s", "w_y_rad_s", "w_z_rad_s",
                 "flags")
_COMMAND_FIELDS = ("state_seq", "state_time_us", "delta_theta_rad", "delta_psi_rad", "delta_phi_rad",
                   "compute_time_us", "flags")


def _records_sequential(f: Any) -> tuple[list[tuple[Channel, Message]], list[Metadata], bool]:
    """Everything readable front to back; False if the file ended mid-record."""
    channels: dict[int, Channel] = {}
    out: list[tuple[Channel, Message]] = []
    metadata: list[Metadata] = []
    try:
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                out.append((channels[record.channel_id], record))
            elif isinstance(record, Metadata):
                metadata.append(record)
    except (McapError, EOFError, KeyError, ValueError, OSError) as exc:
        if not out and not metadata:
            raise NotARecording(f"not a readable MCAP file: {exc}") from None
        return out, metadata, False
    return out, metadata, True


def read_recording(path: str | Path) -> RunData:
    path = Path(path)
    run = RunData(path)
    try:
        f = path.open("rb")
    except OSError as exc:
        raise NotARecording(f"cannot open {path}: {exc.strerror}") from None
    with f:
        head = f.read(8)
        if head != b"\x89MCAP0\r\n":
            raise NotARecording(f"{path} is not an MCAP file" + (" (empty)" if not head else ""))
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except (McapError, EOFError, ValueError, OSError):
            summary = None
        if summary is not None:
            f.seek(0)
            messages = [(c, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
            f.seek(0)
            metadata = list(make_reader(f).iter_metadata())
        else:
            f.seek(0)
            messages, metadata, run.complete = _records_sequential(f)
            run.warnings.append("recording has no summary (cut short?): read sequentially"
                                + ("" if run.complete else " up to the last complete record"))
            run.complete = False
    for md in metadata:
        run.metadata[md.name] = dict(md.metadata)
    _fill(run, messages)
    return run


def _fill(run: RunData, messages: list[tuple[Channel, Message]]) -> None:
    states: list[list[Any]] = []
    commands: list[list[Any]] = []
    steps: list[list[Any]] = []
    view = 1 if run.run.get("role") == "bus-logger" else 0
    state_topic, guidance_topic = STATE_TOPICS[view], GUIDANCE_TOPICS[view]
    for channel, msg in messages:
        topic = channel.topic
        run.topics[topic] += 1
        if channel.message_encoding != "json":
            continue
        if topic == state_topic:
            d = json.loads(msg.data)
            states.append([d[k] for k in _STATE_FIELDS] + [msg.log_time])
        elif topic == COMMAND_TOPIC:
            d = json.loads(msg.data)
            commands.append([d[k] for k in _COMMAND_FIELDS] + [msg.log_time])
        elif topic == STEP_TOPIC:
            d = json.loads(msg.data)
            a = d["applied_rad"]
            steps.append([d["seq"], d["sim_time_us"], a[0], a[1], a[2], d["failsafe"], d["saturated"],
                          -1 if d.get("late_ns") is None else d["late_ns"], msg.log_time])
        elif topic == guidance_topic and run.guidance is None:
            d = json.loads(msg.data)
            run.guidance = (d["pitch_rad"], d["yaw_rad"], d["roll_rad"])
        elif topic == EVENT_TOPIC:
            run.events.append({"log_time": msg.log_time, **json.loads(msg.data)})
    run.states = _columns(states, (*_STATE_FIELDS, "tx_ns"))
    run.commands = _columns(commands, (*_COMMAND_FIELDS, "rx_ns"))
    run.steps = _columns(steps, ("seq", "sim_time_us", "delta_theta_rad", "delta_psi_rad", "delta_phi_rad",
                                 "failsafe", "saturated", "late_ns", "log_time"))
    if not states:
        run.warnings.append(f"no {state_topic} messages: is this a launch-hil recording?")
    if run.guidance is None and states:
        run.warnings.append("no guidance recorded: step metrics need the reference")


_INT_COLUMNS = {"seq", "sim_time_us", "state_seq", "state_time_us", "tx_ns", "rx_ns", "log_time", "late_ns",
                "compute_time_us", "flags", "failsafe", "saturated"}


def _columns(rows: list[list[Any]], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Column arrays; integers (timestamps in ns among them) stay exact as int64."""
    cols = list(zip(*rows)) if rows else [() for _ in names]
    return {n: np.array(col, dtype=np.int64 if n in _INT_COLUMNS else float) for n, col in zip(names, cols)}
