"""The MAVLink 2 mapping of the messages (common dialect, pure bytes in and out).

| message            | MAVLink (common)                                                      |
|--------------------|-----------------------------------------------------------------------|
| VehicleState       | HIL_STATE_QUATERNION: time_usec = sim time, attitude_quaternion       |
|                    | (w, x, y, z) launch->body, rollspeed = w_x, pitchspeed = w_z,         |
|                    | yawspeed = w_y; plus ATTITUDE every `attitude_every` states (display) |
| Guidance           | SET_ATTITUDE_TARGET: q in the same convention, rates/thrust ignored;  |
|                    | time_boot_ms = from_time_us / 1000 (the state time it applies from)   |
| SwingCommand       | HIL_ACTUATOR_CONTROLS: time_usec echoes the state, controls[0..2] =   |
|                    | delta_theta, delta_psi, delta_phi / full scale; controls[15] =         |
|                    | compute time [s]; flags 0 (the autopilot does not know the plant's mode) |
| Heartbeat          | HEARTBEAT: plant MAV_TYPE_ROCKET, autopilot MAV_TYPE_ONBOARD_CONTROLLER;|
|                    | custom_mode = Mode, system_status from Mode and Health                 |
| PlantAnnouncement  | DEBUG_VECT "HIL_CFG": x = swing full scale [rad], y = rate [Hz]        |
| Counters           | SYS_STATUS: errors_count1 = rx, errors_count2 = tx, errors_comm =      |
|                    | rejected (each modulo 2^16)                                            |

A state's seq is not on the wire: it is time_usec * rate / 1e6, with the rate the
plant announced, so states received before the announcement are refused.

Decoding the two loop-rate messages (HIL_STATE_QUATERNION, HIL_ACTUATOR_CONTROLS) takes
a fast path: measured, pymavlink's generic `decode` was 25 us of the 39 us a received
packet cost, most of it building its message object. The fast path uses pymavlink's
own layout data (struct format, CRC_EXTRA) and CRC; everything else, and anything
unusual, goes through pymavlink. tests/test_mavlink.py checks the two agree.
"""

from __future__ import annotations

import hashlib
import math
import struct

from pymavlink.dialects.v20 import common as mavlink2

from protocols.e2e import CounterCheck
from protocols.link import Ignored, Rejection
from protocols.mavlink_signing import SIGNATURE_LEN, SIGNED_FLAG, SignatureVerifier, signing_timestamp_now
from protocols.messages import (
    Counters,
    Guidance,
    Health,
    Heartbeat,
    Message,
    Mode,
    Node,
    ParameterValue,
    PlantAnnouncement,
    SwingCommand,
    VehicleState,
)
from protocols.peer_binding import Address, Peer, PeerBinding
from protocols.quaternion import euler_to_quaternion, quaternion_to_euler

DEFAULT_SYSTEM_ID = {Node.PLANT: 1, Node.AUTOPILOT: 2}
COMPONENT_ID = 1
ANNOUNCE_NAME = b"HIL_CFG"
# Ignore body rates (bits 0-2) and thrust (bit 6): only the attitude is a reference.
ATTITUDE_ONLY_TYPE_MASK = 0b0100_0111
COMPUTE_TIME_CHANNEL = 15

_MAV_TYPE = {Node.PLANT: mavlink2.MAV_TYPE_ROCKET, Node.AUTOPILOT: mavlink2.MAV_TYPE_ONBOARD_CONTROLLER}
_NODE_OF_TYPE = {v: k for k, v in _MAV_TYPE.items()}
_AUTOPILOT_FIELD = {Node.PLANT: mavlink2.MAV_AUTOPILOT_INVALID, Node.AUTOPILOT: mavlink2.MAV_AUTOPILOT_GENERIC}
_STATUS_OF_MODE = {Mode.INIT: mavlink2.MAV_STATE_BOOT, Mode.WAITING: mavlink2.MAV_STATE_STANDBY,
                   Mode.RUNNING: mavlink2.MAV_STATE_ACTIVE, Mode.FAILSAFE: mavlink2.MAV_STATE_CRITICAL,
                   Mode.STOPPED: mavlink2.MAV_STATE_POWEROFF}
_HEALTH_OF_STATUS = {mavlink2.MAV_STATE_CRITICAL: Health.DEGRADED, mavlink2.MAV_STATE_EMERGENCY: Health.FAULT}
# A heartbeat of another MAV_TYPE than the contract's carries no Mode in custom_mode;
# its system_status says as much as it can.
_MODE_OF_STATUS = {mavlink2.MAV_STATE_UNINIT: Mode.INIT, mavlink2.MAV_STATE_BOOT: Mode.INIT,
                   mavlink2.MAV_STATE_CALIBRATING: Mode.INIT, mavlink2.MAV_STATE_STANDBY: Mode.WAITING,
                   mavlink2.MAV_STATE_ACTIVE: Mode.RUNNING, mavlink2.MAV_STATE_CRITICAL: Mode.FAILSAFE,
                   mavlink2.MAV_STATE_EMERGENCY: Mode.FAILSAFE, mavlink2.MAV_STATE_POWEROFF: Mode.STOPPED,
                   mavlink2.MAV_STATE_FLIGHT_TERMINATION: Mode.STOPPED}
MAX_SEQUENCE_STREAMS = 256
_BAD_DATA_REASONS = (("Bad prefix", "garbage"), ("invalid MAVLink CRC", "bad_crc"),
                     ("invalid MAVLink message length", "wrong_length"), ("invalid incompat_flags", "bad_header"),
                     ("Invalid signature", "bad_signature"))


_FAST = {
    cls.id: (cls.unpacker, cls.crc_extra)
    for cls in (mavlink2.MAVLink_hil_state_quaternion_message, mavlink2.MAVLink_hil_actuator_controls_message)
}
_HEADER = struct.Struct("<BBBBBBBH")  # magic, len, incompat, compat, seq, sysid, compid, msgid low 16 bits


def sequence_fields(unit: bytes) -> bytes | None:
    """System id, component id and packet sequence of a MAVLink 2 packet, as three bytes
    (None if the unit is not one): what a review needs to count loss per sender."""
    return bytes((unit[5], unit[6], unit[4])) if len(unit) >= 10 and unit[0] == 0xFD else None


def _x25(data: bytes) -> int:
    return mavlink2.x25crc(data).crc


def _new_mavlink(system_id: int, component_id: int) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


class MavlinkCodec:
    """Encodes messages to MAVLink 2 packets and decodes packets back, for one end of the link."""

    use_fast_path = True  # False: pymavlink packs everything (the tests compare the two)

    def __init__(self, role: Node, system_id: int | None = None, component_id: int = COMPONENT_ID,
                 signing_key: bytes | None = None, require_signed: bool = True, link_id: int = 0,
                 attitude_every: int = 20) -> None:
        self.role = role
        self.system_id = DEFAULT_SYSTEM_ID[role] if system_id is None else system_id
        self.attitude_every = attitude_every
        self._component_id = component_id
        self._encoder = _new_mavlink(self.system_id, component_id)
        self._parser = _new_mavlink(self.system_id, component_id)  # never given the key: see mavlink_signing
        self.verifier: SignatureVerifier | None = None
        if signing_key is not None:
            self._encoder.signing.secret_key = signing_key
            self._encoder.signing.sign_outgoing = True
            self._encoder.signing.link_id = link_id
            self._encoder.signing.timestamp = signing_timestamp_now()
            self.verifier = SignatureVerifier(signing_key, require_signed)
        # The plant sets its own; the autopilot learns them from the plant's announcement.
        self.swing_full_scale_rad: float | None = None
        self.rate_hz: float | None = None
        self._states_sent = 0
        # Per sender and per source address: a rogue with the peer's ids at another address is
        # another stream, and must not make the real peer's next packets look repeated.
        self._last_seq: dict[tuple[int, int, Address], CounterCheck] = {}
        self.peer_events: list[tuple[str, str, int]] = []  # (peer, event, n), drained by the link
        # Set by the link: who may be obeyed, and the address the unit being decoded came from.
        self.binding: PeerBinding | None = None
        self.rx_address: Address = None

    @property
    def tx_sequence(self) -> int:
        """The packet sequence number the next packet goes out with (MAVLink's seq, modulo 256)."""
        return self._encoder.seq

    @tx_sequence.setter
    def tx_sequence(self, seq: int) -> None:
        self._encoder.seq = seq % 256

    # -- encoding ------------------------------------------------------------------------
    def _pack_fast(self, msgid: int, *values: object) -> bytes:
        """The loop-rate messages, packed (and signed) as pymavlink packs and signs them."""
        unpacker, crc_extra = _FAST[msgid]
        payload = unpacker.pack(*values).rstrip(b"\0") or b"\0"  # MAVLink 2 drops trailing zeros, keeps one byte
        end = len(payload)
        enc = self._encoder
        seq = enc.seq
        enc.seq = (seq + 1) % 256
        signing = enc.signing
        flags = SIGNED_FLAG if signing.sign_outgoing else 0
        head = _HEADER.pack(0xFD, end, flags, 0, seq, self.system_id, self._component_id, msgid & 0xFFFF)
        body = head + bytes((msgid >> 16,)) + payload
        packet = body + _x25(body[1:] + bytes((crc_extra,))).to_bytes(2, "little")
        if not flags:
            return packet
        # MAVLink 2 signature: link id, 48-bit timestamp, sha256(key + all before it)[:6].
        packet += bytes((signing.link_id,)) + signing.timestamp.to_bytes(6, "little")
        signing.timestamp += 1
        return packet + hashlib.sha256(signing.secret_key + packet).digest()[:6]

    def _pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        raw = msg.pack(self._encoder)
        self._encoder.seq = (self._encoder.seq + 1) % 256
        return bytes(raw)

    def encode(self, message: Message) -> list[bytes]:
        m = mavlink2
        fast = self.use_fast_path
        if isinstance(message, VehicleState):
            q = euler_to_quaternion(message.phi_rad, message.psi_rad, message.theta_rad)
            if fast:
                units = [self._pack_fast(m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, message.sim_time_us, *q,
                                         message.w_x_rad_s, message.w_z_rad_s, message.w_y_rad_s,
                                         0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)]
            else:
                units = [self._pack(m.MAVLink_hil_state_quaternion_message(
                    message.sim_time_us, q, message.w_x_rad_s, message.w_z_rad_s, message.w_y_rad_s,
                    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))]
            self._states_sent += 1
            if self.attitude_every and (self._states_sent - 1) % self.attitude_every == 0:
                units.append(self._pack(m.MAVLink_attitude_message(
                    (message.sim_time_us // 1000) & 0xFFFFFFFF, message.phi_rad, message.theta_rad, message.psi_rad,
                    message.w_x_rad_s, message.w_z_rad_s, message.w_y_rad_s)))
            return units
        if isinstance(message, SwingCommand):
            fs = self.swing_full_scale_rad
            if fs is None:
                raise ValueError("no swing full scale known yet: the plant has not announced it")
            controls = [0.0] * 16
            controls[0] = message.delta_theta_rad / fs
            controls[1] = message.delta_psi_rad / fs
            controls[2] = message.delta_phi_rad / fs
            controls[COMPUTE_TIME_CHANNEL] = message.compute_time_us * 1e-6
            flags = 0  # the spec's lockstep bit: the autopilot cannot know the plant's mode
            if fast:  # wire order: time_usec, flags, controls[16], mode
                return [self._pack_fast(m.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, message.state_time_us, flags,
                                        *controls, m.MAV_MODE_FLAG_HIL_ENABLED)]
            return [self._pack(m.MAVLink_hil_actuator_controls_message(
                message.state_time_us, controls, m.MAV_MODE_FLAG_HIL_ENABLED, flags))]
        if isinstance(message, Guidance):
            q = euler_to_quaternion(message.roll_rad, message.yaw_rad, message.pitch_rad)
            # time_boot_ms carries the sim time the target applies from, in the states'
            # time base (HIL_STATE_QUATERNION.time_usec): whole milliseconds only.
            if message.from_time_us % 1000:
                raise ValueError(f"guidance from {message.from_time_us} us: not a whole millisecond")
            return [self._pack(m.MAVLink_set_attitude_target_message(
                (message.from_time_us // 1000) & 0xFFFFFFFF, DEFAULT_SYSTEM_ID[self.role.peer], COMPONENT_ID,
                ATTITUDE_ONLY_TYPE_MASK, q, 0.0, 0.0, 0.0, 0.0))]
        if isinstance(message, Heartbeat):
            status = _STATUS_OF_MODE[message.mode]
            if message.health is Health.FAULT:
                status = m.MAV_STATE_EMERGENCY
            elif message.health is Health.DEGRADED:
                status = m.MAV_STATE_CRITICAL
            return [self._pack(m.MAVLink_heartbeat_message(
                _MAV_TYPE[message.node], _AUTOPILOT_FIELD[message.node],
                m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_HIL_ENABLED, int(message.mode), status, 3))]
        if isinstance(message, PlantAnnouncement):
            return [self._pack(m.MAVLink_debug_vect_message(
                ANNOUNCE_NAME, 0, message.swing_full_scale_rad, message.rate_hz, 0.0))]
        if isinstance(message, ParameterValue):
            return [self._pack(m.MAVLink_param_value_message(
                message.name.encode(), message.value, m.MAV_PARAM_TYPE_REAL32, message.count, message.index))]
        if isinstance(message, Counters):
            return [self._pack(m.MAVLink_sys_status_message(
                0, 0, 0, 0, 0, -1, -1, 0, message.rejected_count & 0xFFFF,
                message.rx_count & 0xFFFF, message.tx_count & 0xFFFF, 0, 0))]
        raise TypeError(f"no MAVLink mapping for {type(message).__name__}")

    # -- decoding ------------------------------------------------------------------------
    def decode_datagram(self, raw: bytes) -> list[Message | Rejection | Ignored]:
        """Everything in one datagram; a packet cut off at its end is 'truncated'."""
        n = len(raw)
        if n >= 12 and raw[0] == 0xFD and not raw[2] & ~SIGNED_FLAG & 0xFF:
            # The usual case, one whole MAVLink 2 packet: frame it here and let pymavlink
            # check and unpack it, skipping its byte-at-a-time stream parser.
            expected = raw[1] + 12 + (SIGNATURE_LEN if raw[2] & SIGNED_FLAG else 0)
            if expected == n and self._parser.buf_len() == 0:
                header = _HEADER.unpack_from(raw)
                if raw[9] == 0 and header[7] in _FAST:
                    return [self._fast(raw, header)]
                try:
                    pkt = self._parser.decode(bytearray(raw))
                except mavlink2.MAVError as exc:
                    return [self._decode_packet(mavlink2.MAVLink_bad_data(bytearray(raw), str(exc)))]
                return [self._decode_packet(pkt)]
        out = self.decode_stream(raw)
        if self._parser.buf_len() > 0:
            out.append(Rejection("truncated", f"{self._parser.buf_len()} bytes of an incomplete packet"))
            self.reset_parser()
        return out

    def reset_parser(self) -> None:
        p = self._parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def decode_stream(self, raw: bytes) -> list[Message | Rejection | Ignored]:
        """Packets completed by these bytes (partial packets wait for more, as on TCP or serial)."""
        try:
            packets = self._parser.parse_buffer(raw) or []
        except mavlink2.MAVError as exc:  # robust parsing should prevent this; never let it escape
            self.reset_parser()
            return [Rejection("malformed", str(exc))]
        return [self._decode_packet(p) for p in packets if p is not None]

    def _decode_packet(self, pkt: mavlink2.MAVLink_message) -> Message | Rejection | Ignored:
        if isinstance(pkt, mavlink2.MAVLink_bad_data):
            reason = next((r for text, r in _BAD_DATA_REASONS if text in str(pkt.reason)), "malformed")
            return Rejection(reason, str(pkt.reason))
        if isinstance(pkt, mavlink2.MAVLink_unknown):
            return Rejection("unknown_id", f"MAVLink message id {pkt.get_msgId()}")
        buf = bytes(pkt.get_msgbuf())
        header = pkt.get_header()
        peer = (header.srcSystem, header.srcComponent)
        if self.verifier is not None:
            problem = self.verifier.check(buf)
            if problem is not None:
                if self.binding is not None and isinstance(pkt, mavlink2.MAVLink_heartbeat_message):
                    self.binding.refused_by_signing(Peer(*peer, self.rx_address), pkt.type, problem)
                return Rejection(problem, pkt.get_type())
        problem = self._check_sequence(peer, header.seq)
        if problem is not None:
            return problem
        item = self._to_message(pkt)
        if self.binding is None or isinstance(item, (Rejection, Ignored)):
            return item
        mav_type = pkt.type if isinstance(pkt, mavlink2.MAVLink_heartbeat_message) else None
        return self.binding.admit(Peer(*peer, self.rx_address), item, mav_type) or item

    def _fast(self, raw: bytes, header: tuple[int, ...]) -> Message | Rejection | Ignored:
        """One whole, framed HIL_STATE_QUATERNION or HIL_ACTUATOR_CONTROLS packet."""
        _, mlen, _, _, seq, sysid, compid, msgid = header
        unpacker, crc_extra = _FAST[msgid]
        end = 10 + mlen
        if int.from_bytes(raw[end:end + 2], "little") != _x25(raw[1:end] + bytes((crc_extra,))):
            return Rejection("bad_crc", f"MAVLink message id {msgid}")
        if self.verifier is not None:
            problem = self.verifier.check(raw)
            if problem is not None:
                return Rejection(problem, f"MAVLink message id {msgid}")
        problem = self._check_sequence((sysid, compid), seq)
        if problem is not None:
            return problem
        payload = raw[10:end]
        if len(payload) < unpacker.size:  # MAVLink 2 drops trailing zero bytes
            payload = payload + bytes(unpacker.size - len(payload))
        v = unpacker.unpack_from(payload)
        if msgid == mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            # time_usec, q[4], rollspeed, pitchspeed, yawspeed, ...
            item = self._state(v[0], v[1:5], v[5], v[6], v[7])
        else:
            item = self._command(v[0], v[2:18])  # time_usec, flags, controls[16], mode
        binding = self.binding
        if binding is None or isinstance(item, Rejection):
            return item
        bound = binding.peer  # the bound peer's own packets, every period: no Peer built for them
        if bound is not None and bound.system_id == sysid and bound.component_id == compid \
                and bound.address == self.rx_address:
            return item
        return binding.admit(Peer(sysid, compid, self.rx_address), item) or item

    def _state(self, time_usec: int, q: tuple[float, ...] | list[float], rollspeed: float, pitchspeed: float,
               yawspeed: float) -> Message | Rejection:
        if self.rate_hz is None:
            return Rejection("awaiting_announcement", "state before the plant announced its rate")
        try:
            phi, psi, theta = quaternion_to_euler(q)
        except ValueError as exc:
            return Rejection("out_of_range", str(exc))
        seq = round(time_usec * self.rate_hz / 1e6)
        return VehicleState(seq, time_usec, phi, psi, theta, rollspeed, yawspeed, pitchspeed, 0)  # no flags on the wire

    def _command(self, time_usec: int, c: tuple[float, ...] | list[float]) -> Message | Rejection:
        fs = self.swing_full_scale_rad
        if fs is None:
            return Rejection("awaiting_announcement", "command before a full scale was known")
        if not all(math.isfinite(v) for v in c[:3]):
            return Rejection("non_finite", f"controls {list(c[:3])}")
        if any(abs(v) > 1.0 for v in c[:3]):
            return Rejection("out_of_range", f"|controls| > 1: {list(c[:3])}")
        compute_s = c[COMPUTE_TIME_CHANNEL]
        compute_us = round(compute_s * 1e6) if math.isfinite(compute_s) and 0 <= compute_s < 1e3 else 0
        return SwingCommand(-1, time_usec, c[0] * fs, c[1] * fs, c[2] * fs, compute_us, 0)

    def _check_sequence(self, peer: tuple[int, int], seq: int) -> Rejection | None:
        """Per-peer packet sequence: duplicates and late packets refused, gaps counted; a peer
        that restarted (its sequence advancing from elsewhere) is followed after 3 packets."""
        key = (*peer, self.rx_address)
        check = self._last_seq.get(key)
        if check is None:
            if len(self._last_seq) >= MAX_SEQUENCE_STREAMS:  # a flood of forged addresses stays bounded
                self._last_seq.pop(next(iter(self._last_seq)))
            check = self._last_seq[key] = CounterCheck(modulus=256, max_jump=128)
        name = f"mavlink:{peer[0]}/{peer[1]}"
        last = check.last
        reason, lost = check.check(seq)
        if lost:
            self.peer_events.append((name, "lost", lost))
        if reason == "repeated_counter":
            return Rejection("duplicate", f"{name} seq {seq} again")
        if reason is not None:
            self.peer_events.append((name, "out_of_order", 1))
            return Rejection("out_of_order", f"{name} seq {seq} after {last}")
        return None

    def _to_message(self, pkt: mavlink2.MAVLink_message) -> Message | Rejection | Ignored:
        kind = pkt.get_type()
        if kind == "HIL_STATE_QUATERNION":
            return self._state(pkt.time_usec, pkt.attitude_quaternion, pkt.rollspeed, pkt.pitchspeed, pkt.yawspeed)
        if kind == "HIL_ACTUATOR_CONTROLS":
            return self._command(pkt.time_usec, pkt.controls)
        if kind == "SET_ATTITUDE_TARGET":
            try:
                roll, yaw, pitch = quaternion_to_euler(pkt.q)
            except ValueError as exc:
                return Rejection("out_of_range", str(exc))
            return Guidance(pitch, yaw, roll, pkt.time_boot_ms * 1000)
        if kind == "HEARTBEAT":
            node = _NODE_OF_TYPE.get(pkt.type)
            if self.role is Node.PLANT:
                # Any heartbeat may be an autopilot's (a plain pymavlink one says MAV_TYPE_GENERIC):
                # the binding decides which one is obeyed.
                node = Node.AUTOPILOT
            elif node is not Node.PLANT:
                return Ignored(f"HEARTBEAT from MAV_TYPE {pkt.type}")
            health = _HEALTH_OF_STATUS.get(pkt.system_status, Health.OK)
            if pkt.type != _MAV_TYPE[node]:
                return Heartbeat(node, _MODE_OF_STATUS.get(pkt.system_status, Mode.RUNNING), health)
            try:
                mode = Mode(pkt.custom_mode)
            except ValueError:
                return Rejection("out_of_range", f"custom_mode {pkt.custom_mode}")
            return Heartbeat(node, mode, health)
        if kind == "DEBUG_VECT" and pkt.name.encode() == ANNOUNCE_NAME:
            return PlantAnnouncement(float(pkt.x), float(pkt.y))
        if kind == "SYS_STATUS":
            return Counters(self.role.peer, pkt.errors_count2, pkt.errors_count1, pkt.errors_comm)
        if kind == "PARAM_VALUE" and self.role is Node.PLANT:
            return ParameterValue(pkt.param_id, float(pkt.param_value), pkt.param_index, pkt.param_count)
        return Ignored(kind)
