"""The CAN mapping of the messages: frames of `hil.dbc`, encoded and decoded with cantools.

Raw units are SocketCAN `struct can_frame` images (16 bytes: u32 can_id with the
EFF/RTR/ERR flags, u8 length, 3 pad bytes, 8 data bytes; little endian), the form a
frame has on a Linux CAN socket and what `candump` reads.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from importlib import resources
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import cantools

from protocols.e2e import COUNTER_MODULUS, CounterCheck, frame_crc
from protocols.link import Ignored, Rejection
from protocols.messages import (
    CommandFlags,
    Counters,
    Guidance,
    Health,
    Heartbeat,
    Message,
    Mode,
    Node,
    PlantAnnouncement,
    StateFlags,
    SwingCommand,
    VehicleState,
)

CAN_FRAME = struct.Struct("<IB3x8s")
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
SEQ_MODULUS = 256
STATE_FRAMES = ("PLANT_ATTITUDE", "PLANT_ROLL", "PLANT_RATES")
COMMAND_FRAMES = ("AP_SWING_A", "AP_SWING_B")
SENDER = {"PLANT": Node.PLANT, "AUTOPILOT": Node.AUTOPILOT}
STATUS_FRAME = {Node.PLANT: "PLANT_STATUS", Node.AUTOPILOT: "AP_STATUS"}
COUNTERS_FRAME = {Node.PLANT: "PLANT_COUNTERS", Node.AUTOPILOT: "AP_COUNTERS"}


def load_database() -> cantools.database.can.Database:
    """The project's DBC, loaded strictly (overlaps and overruns are errors)."""
    import cantools  # here, not at the top: a MAVLink-only process never pays its 0.15 s import

    text = (resources.files("protocols") / "hil.dbc").read_text(encoding="utf-8")
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def pack_frame(can_id: int, data: bytes) -> bytes:
    return CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\0"))


def unpack_frame(raw: bytes) -> tuple[int, int, bytes]:
    """(can_id with flags, length, data[:length]) of a struct can_frame image."""
    can_id, length, data = CAN_FRAME.unpack(raw)
    return can_id, length, data[: min(length, 8)]


CAN_ID_MASK = 0x1FFFFFFF
ALIVE_COUNTER_MASK = 0x0F


def counter_fields(unit: bytes) -> bytes | None:
    """The can_id (4 bytes, little endian, flags included) and the byte holding the alive
    counter (data byte 1, low nibble) of a can_frame image; None if the unit is not one."""
    return unit[0:4] + unit[9:10] if len(unit) == CAN_FRAME.size else None


def wrap_angle(rad: float) -> float:
    """Into [-pi, pi): Euler angles are periodic, the wire's range is not."""
    return (rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class _Partial:
    seq: int
    signals: dict[str, Any] = field(default_factory=dict)
    frames: set[str] = field(default_factory=set)
    flags: int = 0  # the sample's flags travel in its first frame only


class CanCodec:
    """One end's view of the bus: encoder with alive counters, decoder with E2E checks.

    role None is a bus monitor (the `hil record` logger): it decodes every frame and
    sends nothing.
    """

    def __init__(self, role: Node | None, db: cantools.database.can.Database | None = None) -> None:
        self.role = role
        self.db = db or load_database()
        self._by_name = {m.name: m for m in self.db.messages}
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._ranges = {m.name: {s.name: (s.minimum, s.maximum) for s in m.signals} for m in self.db.messages}
        self._deflection_step = self._by_name["AP_SWING_A"].get_signal_by_name("DeltaTheta").scale
        self._tx_counter: dict[int, int] = {}
        self._rx_counter: dict[int, CounterCheck] = {}
        self._partial: dict[str, _Partial | None] = {"state": None, "command": None}
        # The plant sets these; the autopilot learns them from PLANT_STATUS.
        self.rate_hz: float | None = None
        self.swing_full_scale_rad: float | None = None
        self.mode = Mode.INIT
        self.health = Health.OK
        self._full_seq: int | None = None
        self.peer_events: list[tuple[str, str, int]] = []

    @property
    def tx_counters(self) -> dict[int, int]:
        """The alive counter each frame id last went out with (a copy); the next is one more."""
        return dict(self._tx_counter)

    @tx_counters.setter
    def tx_counters(self, counters: dict[int, int]) -> None:
        self._tx_counter = {frame_id: c % COUNTER_MODULUS for frame_id, c in counters.items()}

    @property
    def deflection_step_rad(self) -> float:
        """The DBC's resolution of a swing command."""
        return self._deflection_step

    # -- encoding ------------------------------------------------------------------------
    def _frame(self, name: str, signals: dict[str, Any]) -> bytes:
        """One frame with its alive counter and CRC; signals must be in range (see _clip)."""
        msg = self._by_name[name]
        counter = (self._tx_counter.get(msg.frame_id, -1) + 1) % COUNTER_MODULUS
        self._tx_counter[msg.frame_id] = counter
        if "Flags" in self._ranges[name]:
            signals.setdefault("Flags", 0)
        # strict=False: _clip has already put every value in range, and cantools'
        # own range check was half the cost of an encode.
        data = bytearray(msg.encode({"CRC": 0, "Counter": counter, **signals}, scaling=True, strict=False))
        data[0] = frame_crc(msg.frame_id, bytes(data))
        return pack_frame(msg.frame_id, bytes(data))

    def _clip(self, name: str, signals: dict[str, Any]) -> bool:
        """Clip every signal to its DBC range in place; True if any value was clipped."""
        clipped = False
        for key, value in signals.items():
            lo, hi = self._ranges[name][key]
            if value < lo:
                signals[key], clipped = lo, True
            elif value > hi:
                signals[key], clipped = hi, True
        return clipped

    def _sample(self, frames: list[tuple[str, dict[str, Any]]], flags: int, clipped_flag: int) -> list[bytes]:
        clipped = False
        for name, signals in frames:
            clipped |= self._clip(name, signals)
        frames[0][1]["Flags"] = (flags | (clipped_flag if clipped else 0)) & 0xF
        return [self._frame(name, signals) for name, signals in frames]

    def encode(self, message: Message) -> list[bytes]:
        if isinstance(message, VehicleState):
            seq = message.seq % SEQ_MODULUS
            return self._sample([
                ("PLANT_ATTITUDE", {"Seq": seq, "Theta": wrap_angle(message.theta_rad),
                                    "Psi": wrap_angle(message.psi_rad)}),
                ("PLANT_ROLL", {"Seq": seq, "Phi": wrap_angle(message.phi_rad), "WX": message.w_x_rad_s}),
                ("PLANT_RATES", {"Seq": seq, "WY": message.w_y_rad_s, "WZ": message.w_z_rad_s}),
            ], message.flags, StateFlags.CLIPPED)
        if isinstance(message, SwingCommand):
            seq = message.state_seq % SEQ_MODULUS
            d = [self.quantise_deflection(v) for v in message.deltas_rad]
            return self._sample([
                ("AP_SWING_A", {"Seq": seq, "DeltaTheta": d[0], "DeltaPsi": d[1]}),
                ("AP_SWING_B", {"Seq": seq, "DeltaPhi": d[2], "ComputeTime": message.compute_time_us}),
            ], message.flags, CommandFlags.CLIPPED)
        if isinstance(message, Guidance):
            if message.from_time_us:
                raise ValueError("PLANT_GUIDANCE carries no time: send the guidance just before its first state")
            signals = {"PitchRef": message.pitch_rad, "YawRef": message.yaw_rad, "RollRef": message.roll_rad}
            if self._clip("PLANT_GUIDANCE", signals):
                # A clipped reference would be a different command, silently: refuse to send it.
                raise ValueError(f"guidance {message.as_tuple()} rad does not fit PLANT_GUIDANCE's range")
            return [self._frame("PLANT_GUIDANCE", signals)]
        if isinstance(message, Heartbeat):
            signals: dict[str, Any] = {"Mode": int(message.mode), "Health": int(message.health)}
            if message.node is Node.PLANT:
                # The announcement rides in this frame too: it repeats the last mode said.
                self.mode, self.health = message.mode, message.health
                if self.rate_hz is None or self.swing_full_scale_rad is None:
                    raise ValueError("the plant's CAN heartbeat needs rate_hz and swing_full_scale_rad set")
                signals |= {"RateHz": round(self.rate_hz), "SwingFullScale": self.swing_full_scale_rad}
            self._clip(STATUS_FRAME[message.node], signals)
            return [self._frame(STATUS_FRAME[message.node], signals)]
        if isinstance(message, PlantAnnouncement):
            # On CAN the announcement rides in PLANT_STATUS, with the heartbeat.
            self.rate_hz, self.swing_full_scale_rad = message.rate_hz, message.swing_full_scale_rad
            return self.encode(Heartbeat(Node.PLANT, self.mode, self.health))
        if isinstance(message, Counters):
            return [self._frame(COUNTERS_FRAME[message.node], {
                "TxCount": message.tx_count & 0xFFFF, "RxCount": message.rx_count & 0xFFFF,
                "RejectedCount": message.rejected_count & 0xFFFF})]
        raise TypeError(f"no CAN mapping for {type(message).__name__}")

    def quantise_deflection(self, rad: float) -> float:
        """The wire value of a deflection: nearest step, but toward zero where the nearest step
        lies beyond the announced full scale, so a saturated command (exactly full scale) never
        goes out larger than the plant accepts."""
        step = self._deflection_step
        q = round(rad / step) * step
        fs = self.swing_full_scale_rad
        if fs is not None and abs(q) > fs >= abs(rad):
            q = math.trunc(rad / step) * step
        return q

    # -- decoding ------------------------------------------------------------------------
    def decode(self, raw: bytes) -> list[Message | Rejection | Ignored]:
        if len(raw) != CAN_FRAME.size:
            return [Rejection("malformed", f"{len(raw)}-byte unit is not a can_frame")]
        can_id, length, data = unpack_frame(raw)
        if can_id & CAN_ERR_FLAG:
            return [Rejection("error_frame", f"bus error frame 0x{can_id & 0x1FFFFFFF:x}")]
        if can_id & CAN_RTR_FLAG:
            return [Ignored("remote_frame")]
        msg = None if can_id & CAN_EFF_FLAG else self._by_id.get(can_id)
        if msg is None:
            return [Rejection("unknown_id", f"id 0x{can_id & 0x1FFFFFFF:x}")]
        if length != msg.length:
            return [Rejection("wrong_length", f"{msg.name} with {length} bytes, expected {msg.length}")]
        sender = SENDER[msg.senders[0]]
        if self.role is sender:
            return [Rejection("unexpected_sender", f"{msg.name} is sent by {sender.name}, as this node is")]
        if data[0] != frame_crc(can_id, data):
            return [Rejection("bad_crc", msg.name)]
        reason, lost = self._rx_counter.setdefault(can_id, CounterCheck()).check(data[1] & 0x0F)
        if lost:
            self.peer_events.append((f"can:{msg.name}", "lost", lost))
        if reason is not None:
            return [Rejection(reason, msg.name)]
        values = msg.decode(data, decode_choices=False, scaling=True)
        for s, v in values.items():
            lo, hi = self._ranges[msg.name][s]
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                return [Rejection("non_finite", f"{msg.name}.{s}")]
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                return [Rejection("out_of_range", f"{msg.name}.{s} = {v}")]
        return self._interpret(msg.name, values)

    def _assemble(self, kind: str, frames: tuple[str, ...], name: str, values: dict[str, Any]) -> tuple[
            list[Rejection], _Partial | None]:
        """Collect the frames of one sample; returns (rejections, completed sample or None)."""
        out: list[Rejection] = []
        part = self._partial[kind]
        seq = int(values["Seq"])
        if part is not None and part.seq != seq:
            out.append(Rejection("incomplete_sample", f"{kind} seq {part.seq}: missing "
                                 f"{sorted(set(frames) - part.frames)}"))
            part = None
        if part is None:
            part = _Partial(seq)
        if name in part.frames:
            self._partial[kind] = None
            return [*out, Rejection("duplicate", f"{name} twice for {kind} seq {seq}")], None
        part.frames.add(name)
        part.signals.update(values)
        if name == frames[0]:
            part.flags = int(values["Flags"])
        if len(part.frames) == len(frames):
            self._partial[kind] = None
            return out, part
        self._partial[kind] = part
        return out, None

    def _interpret(self, name: str, v: dict[str, Any]) -> list[Message | Rejection | Ignored]:
        if name in STATE_FRAMES:
            out, done = self._assemble("state", STATE_FRAMES, name, v)
            if done is None:
                return list(out)
            if self.rate_hz is None:
                return [*out, Rejection("awaiting_announcement", "state before PLANT_STATUS gave the rate")]
            seq = self._unwrap(done.seq)
            s = done.signals
            return [*out, VehicleState(seq, round(seq * 1e6 / self.rate_hz), s["Phi"], s["Psi"], s["Theta"],
                                       s["WX"], s["WY"], s["WZ"], done.flags)]
        if name in COMMAND_FRAMES:
            out, done = self._assemble("command", COMMAND_FRAMES, name, v)
            if done is None:
                return list(out)
            s = done.signals
            # state_seq/time hold the 8-bit echo until the link resolves them.
            return [*out, SwingCommand(done.seq, -1, s["DeltaTheta"], s["DeltaPsi"], s["DeltaPhi"],
                                       int(s["ComputeTime"]), done.flags)]
        if name == "PLANT_GUIDANCE":
            return [Guidance(v["PitchRef"], v["YawRef"], v["RollRef"])]
        if name in ("PLANT_STATUS", "AP_STATUS"):
            node = Node.PLANT if name == "PLANT_STATUS" else Node.AUTOPILOT
            try:
                beat = Heartbeat(node, Mode(int(v["Mode"])), Health(int(v["Health"])))
            except ValueError:
                return [Rejection("out_of_range", f"{name} mode/health {v['Mode']}/{v['Health']}")]
            if node is Node.PLANT:
                if beat.mode in (Mode.INIT, Mode.WAITING, Mode.STOPPED):
                    # No run going on: the next run's samples count from 0 again, and a plant
                    # that said it stops restarts its alive counters (its own status frame's
                    # check is kept while it is still talking).
                    self._full_seq = None
                    status_id = self._by_name[name].frame_id
                    status = self._rx_counter.get(status_id)
                    self._rx_counter = {} if beat.mode is Mode.STOPPED or status is None else {status_id: status}
                if not v["SwingFullScale"] > 0.0:
                    return [Rejection("out_of_range", f"SwingFullScale {v['SwingFullScale']}")]
                announcement = PlantAnnouncement(float(v["SwingFullScale"]), float(v["RateHz"]))
                if self.role is not Node.PLANT:
                    self.rate_hz, self.swing_full_scale_rad = announcement.rate_hz, announcement.swing_full_scale_rad
                return [beat, announcement]
            return [beat]
        if name in ("PLANT_COUNTERS", "AP_COUNTERS"):
            node = Node.PLANT if name == "PLANT_COUNTERS" else Node.AUTOPILOT
            return [Counters(node, int(v["TxCount"]), int(v["RxCount"]), int(v["RejectedCount"]))]
        return [Ignored(name)]

    def _unwrap(self, seq8: int) -> int:
        """Full sample index from its low 8 bits, assuming the stream moves forward."""
        if self._full_seq is None:
            self._full_seq = seq8
        else:
            self._full_seq += (seq8 - self._full_seq) % SEQ_MODULUS
        return self._full_seq
