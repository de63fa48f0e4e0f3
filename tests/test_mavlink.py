"""MAVLink mapping: round trips, an independent pymavlink parser, integrity, signing, bad input."""

from __future__ import annotations

import math
import os
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as reference_dialect

from protocols.link import Ignored, Rejection
from protocols.mavlink_codec import MavlinkCodec
from protocols.mavlink_link import MavlinkLink
from protocols.mavlink_signing import SigningKeyError, key_from_text, load_key
from protocols.messages import (
    Counters,
    Guidance,
    Health,
    Heartbeat,
    Mode,
    Node,
    PlantAnnouncement,
    SwingCommand,
    VehicleState,
)

FULL_SCALE = 400.0
F32 = 2.0**-23  # float32 relative precision


def plant_codec(**kw) -> MavlinkCodec:
    c = MavlinkCodec(Node.PLANT, attitude_every=0, **kw)
    c.swing_full_scale_rad, c.rate_hz = FULL_SCALE, 1000.0
    return c


def autopilot_codec(**kw) -> MavlinkCodec:
    c = MavlinkCodec(Node.AUTOPILOT, **kw)
    c.swing_full_scale_rad, c.rate_hz = FULL_SCALE, 1000.0
    return c


def messages_of(items):
    return [i for i in items if not isinstance(i, (Rejection, Ignored))]


def reference_parse(raw: bytes):
    """A fresh pymavlink parser, strict (not robust): raises on any CRC or framing error."""
    mav = reference_dialect.MAVLink(None)
    return mav.parse_buffer(raw)


angles = st.floats(-1.4, 1.4)
rates = st.floats(-50.0, 50.0)


@settings(max_examples=200)
@given(st.integers(0, 10**7), angles, angles, angles, rates, rates, rates)
def test_state_round_trip_within_float32(seq, phi, psi, theta, wx, wy, wz):
    state = VehicleState(seq, seq * 1000, phi, psi, theta, wx, wy, wz)
    units = plant_codec().encode(state)
    [out] = messages_of(autopilot_codec().decode_datagram(units[0]))
    assert out.seq == seq and out.sim_time_us == seq * 1000
    # float32 quaternion components: angle error of a few float32 ulps.
    assert (out.phi_rad, out.psi_rad, out.theta_rad) == pytest.approx((phi, psi, theta), abs=1e-6)
    assert (out.w_x_rad_s, out.w_y_rad_s, out.w_z_rad_s) == pytest.approx((wx, wy, wz), rel=F32, abs=1e-30)


@settings(max_examples=200)
@given(st.floats(-FULL_SCALE, FULL_SCALE), st.floats(-FULL_SCALE, FULL_SCALE), st.floats(-FULL_SCALE, FULL_SCALE),
       st.integers(0, 999_999))
def test_command_round_trip_within_float32_of_full_scale(d1, d2, d3, compute_us):
    plant = plant_codec()
    cmd = SwingCommand(7, 7000, d1, d2, d3, compute_us)
    [raw] = autopilot_codec().encode(cmd)
    [out] = messages_of(plant.decode_datagram(raw))
    assert out.state_time_us == 7000 and out.compute_time_us == pytest.approx(compute_us, abs=1)
    for a, b in zip(out.deltas_rad, cmd.deltas_rad):
        assert abs(a - b) <= FULL_SCALE * F32


def test_other_messages_round_trip():
    plant, ap = plant_codec(), autopilot_codec()
    for msg, sender, receiver in [
        (Guidance(1.0, 0.75, 0.5), plant, ap),
        (Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK), plant, ap),
        (Heartbeat(Node.AUTOPILOT, Mode.FAILSAFE, Health.DEGRADED), ap, plant),
        (PlantAnnouncement(400.0, 1000.0), plant, ap),
        (Counters(Node.AUTOPILOT, 70000, 123, 5), ap, plant),
    ]:
        [out] = messages_of(receiver.decode_datagram(sender.encode(msg)[0]))
        if isinstance(msg, Guidance):
            assert out.as_tuple() == pytest.approx(msg.as_tuple(), abs=1e-6)
        elif isinstance(msg, Counters):
            assert out == Counters(Node.AUTOPILOT, 70000 & 0xFFFF, 123, 5)
        else:
            assert out == msg


def test_independent_parser_reads_what_we_send():
    plant, ap = plant_codec(), autopilot_codec()
    theta = 0.9
    [state_raw] = plant.encode(VehicleState(3, 3000, 0.0, 0.0, theta, 0.1, 0.2, 0.3))
    [hs] = reference_parse(state_raw)
    assert hs.get_type() == "HIL_STATE_QUATERNION" and hs.time_usec == 3000
    assert hs.attitude_quaternion == pytest.approx([math.cos(theta / 2), 0, 0, math.sin(theta / 2)], abs=1e-7)
    assert (hs.rollspeed, hs.pitchspeed, hs.yawspeed) == pytest.approx((0.1, 0.3, 0.2))
    [cmd_raw] = ap.encode(SwingCommand(3, 3000, 200.0, -100.0, 40.0))
    [hc] = reference_parse(cmd_raw)
    assert hc.get_type() == "HIL_ACTUATOR_CONTROLS" and hc.time_usec == 3000
    assert hc.controls[:3] == pytest.approx([0.5, -0.25, 0.1])
    [hb] = reference_parse(plant.encode(Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK))[0])
    assert hb.type == reference_dialect.MAV_TYPE_ROCKET and hb.get_srcSystem() == 1
    [att] = reference_parse(MavlinkCodec(Node.PLANT, attitude_every=1).encode(
        VehicleState(0, 0, 0.1, 0.2, 0.3, 0, 0, 0))[1])
    assert att.get_type() == "ATTITUDE" and (att.roll, att.pitch, att.yaw) == pytest.approx((0.1, 0.3, 0.2))
    [sat] = reference_parse(plant.encode(Guidance(0.5, 0.0, 0.0))[0])
    assert sat.get_type() == "SET_ATTITUDE_TARGET" and sat.type_mask == 0b0100_0111


def test_attitude_display_rate():
    codec = MavlinkCodec(Node.PLANT, attitude_every=20)
    counts = [len(codec.encode(VehicleState(k, k * 1000, 0, 0, 0, 0, 0, 0))) for k in range(100)]
    assert sum(c == 2 for c in counts) == 5 and counts[0] == 2


def test_commands_beyond_full_scale_or_not_finite_are_rejected():
    plant = plant_codec()
    ap = autopilot_codec()
    for deltas, reason in [((401.0, 0, 0), "out_of_range"), ((0, -1e6, 0), "out_of_range"),
                           ((math.nan, 0, 0), "non_finite"), ((0, 0, math.inf), "non_finite")]:
        [raw] = ap.encode(SwingCommand(1, 1000, *deltas))
        [out] = plant.decode_datagram(raw)
        assert isinstance(out, Rejection) and out.reason == reason


def test_state_before_announcement_is_refused():
    [raw] = plant_codec().encode(VehicleState(1, 1000, 0, 0, 0, 0, 0, 0))
    [out] = MavlinkCodec(Node.AUTOPILOT).decode_datagram(raw)
    assert isinstance(out, Rejection) and out.reason == "awaiting_announcement"


def _packets(n: int = 3) -> list[bytes]:
    ap = autopilot_codec()
    return [ap.encode(SwingCommand(k, k * 1000, 1.0 + k, -2.0, 3.0))[0] for k in range(n)]


def test_every_single_bit_flip_is_rejected():
    raw = _packets(1)[0]
    for bit in range(len(raw) * 8):
        flipped = bytearray(raw)
        flipped[bit // 8] ^= 1 << (bit % 8)
        items = plant_codec().decode_datagram(bytes(flipped))
        assert not messages_of(items), f"bit {bit} flip accepted"
        assert any(isinstance(i, Rejection) for i in items)


@settings(max_examples=300)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise(data):
    for codec in (plant_codec(), autopilot_codec()):
        for item in codec.decode_datagram(data) + codec.decode_stream(data):
            assert isinstance(item, (Rejection, Ignored)) or hasattr(item, "__dataclass_fields__")


@settings(max_examples=200)
@given(st.data())
def test_truncated_oversized_and_multi_flip_never_raise(data):
    raw = _packets(1)[0]
    cut = data.draw(st.integers(0, len(raw) - 1))
    items = plant_codec().decode_datagram(raw[:cut])
    assert not messages_of(items)
    assert cut == 0 or any(isinstance(i, Rejection) for i in items)
    noisy = bytearray(raw + data.draw(st.binary(min_size=1, max_size=300)))
    for bit in data.draw(st.lists(st.integers(0, len(noisy) * 8 - 1), min_size=2, max_size=8)):
        noisy[bit // 8] ^= 1 << (bit % 8)
    plant_codec().decode_datagram(bytes(noisy))  # must not raise


def test_truncated_packet_is_named():
    raw = _packets(1)[0]
    [out] = plant_codec().decode_datagram(raw[:-5])
    assert out.reason == "truncated"
    codec = plant_codec()
    assert [i.reason for i in codec.decode_datagram(raw[:-5])] == ["truncated"]
    assert messages_of(codec.decode_datagram(raw))  # the parser recovered for the next datagram


def test_sequence_gaps_duplicates_and_reorder_per_peer():
    p = _packets(6)
    codec = plant_codec()
    results = [codec.decode_datagram(p[i]) for i in (0, 1, 1, 3, 2, 5)]
    reasons = [r[0].reason if isinstance(r[0], Rejection) else "ok" for r in results]
    assert reasons == ["ok", "ok", "duplicate", "ok", "out_of_order", "ok"]
    lost = sum(n for peer, event, n in codec.peer_events if event == "lost")
    assert lost == 2 and all(peer == "mavlink:2/1" for peer, _, _ in codec.peer_events)


def test_unknown_message_id_rejected():
    raw = bytearray(_packets(1)[0])
    raw[7:10] = (60000).to_bytes(3, "little")  # an id no dialect defines
    from pymavlink.generator.mavcrc import x25crc

    crc = x25crc(bytes(raw[1:-2]))  # unknown id: no CRC_EXTRA, but the framing is valid
    raw[-2:] = struct.pack("<H", crc.crc)
    [out] = plant_codec().decode_datagram(bytes(raw))
    assert isinstance(out, Rejection) and out.reason == "unknown_id"


KEY = key_from_text("correct horse battery staple")
OTHER = key_from_text("wrong key")


def test_signing_accepts_signed_rejects_unsigned_wrong_key_and_replay():
    signed_ap = autopilot_codec(signing_key=KEY)
    plant = plant_codec(signing_key=KEY)
    good = [signed_ap.encode(SwingCommand(k, k * 1000, 1.0, 0, 0))[0] for k in range(3)]
    assert good[0][2] & 0x01  # incompat flag: signed
    assert messages_of(plant.decode_datagram(good[0]))
    assert messages_of(plant.decode_datagram(good[1]))
    [replayed] = plant.decode_datagram(good[0])
    assert replayed.reason == "replay"
    [unsigned] = plant.decode_datagram(autopilot_codec().encode(SwingCommand(5, 5000, 1.0, 0, 0))[0])
    assert unsigned.reason == "unsigned"
    [wrong] = plant.decode_datagram(autopilot_codec(signing_key=OTHER).encode(SwingCommand(6, 6000, 1, 0, 0))[0])
    assert wrong.reason == "bad_signature"
    assert messages_of(plant.decode_datagram(good[2]))  # a forged packet did not lock the stream out


def test_signing_optional_unsigned_allowed():
    plant = plant_codec(signing_key=KEY, require_signed=False)
    assert messages_of(plant.decode_datagram(autopilot_codec().encode(SwingCommand(1, 1000, 1.0, 0, 0))[0]))


def test_old_capture_on_a_new_stream_is_a_replay():
    sender = autopilot_codec(signing_key=KEY)
    sender._encoder.signing.timestamp -= 10 * 60 * 100_000  # ten minutes ago
    [out] = plant_codec(signing_key=KEY).decode_datagram(sender.encode(SwingCommand(1, 1000, 1.0, 0, 0))[0])
    assert out.reason == "replay"


def test_key_loading(tmp_path, monkeypatch):
    hex_key = "ab" * 32
    f = tmp_path / "key"
    f.write_text(hex_key + "\n")
    f.chmod(0o600)
    assert load_key(f) == bytes.fromhex(hex_key)
    f.chmod(0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_key(f)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(tmp_path / "missing")
    monkeypatch.setenv("HIL_MAVLINK_KEY", "passphrase")
    assert load_key() == key_from_text("passphrase") and len(load_key()) == 32
    monkeypatch.delenv("HIL_MAVLINK_KEY")
    assert load_key() is None


@pytest.mark.timeout(30)
def test_links_over_udp_loopback_count_and_reject(free_udp_port):
    url = f"127.0.0.1:{free_udp_port}"
    with MavlinkLink(Node.PLANT, f"udpin:{url}") as plant, MavlinkLink(Node.AUTOPILOT, f"udpout:{url}") as ap:
        plant.announce(FULL_SCALE, 1000.0)
        ap.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))
        assert isinstance(plant.recv(5.0).message, Heartbeat)
        plant.send(Heartbeat(Node.PLANT, Mode.WAITING, Health.OK))  # the autopilot binds on it
        assert isinstance(ap.recv(5.0).message, Heartbeat)
        plant.send(PlantAnnouncement(FULL_SCALE, 1000.0))
        assert isinstance(ap.recv(5.0).message, PlantAnnouncement)
        t_sent = plant.send(VehicleState(4, 4000, 0, 0, 0.5, 0, 0, 0))
        state = ap.recv(5.0)
        assert state.message.theta_rad == pytest.approx(0.5, abs=1e-6) and state.rx_time_ns > t_sent
        ap.send(SwingCommand(4, 4000, 1.0, 2.0, 3.0))
        got = plant.recv(5.0)
        assert got.message.state_seq == 4 and got.rx_time_ns > t_sent and got.raw[0] == 0xFD
        ap.send(SwingCommand(9, 9000, 1.0, 2.0, 3.0))  # answers nothing the plant sent
        ap.conn.write(os.urandom(40))
        ap.conn.write(b"\xfd\x09garbage")
        assert plant.recv(0.5) is None
        assert plant.counters.rejected["unknown_state_echo"] == 1
        assert plant.counters.rejected_total >= 3
        assert plant.counters.received["SwingCommand"] == 1


@settings(max_examples=200)
@given(st.integers(0, 2**40), angles, angles, angles, rates, rates, st.sampled_from([0.0, 1.0]))
def test_fast_path_agrees_with_pymavlink_path(t_us, phi, psi, theta, wx, wy, zero_tail):
    """The datagram fast path and pymavlink's own stream parser decode identically."""
    state_raw = plant_codec().encode(VehicleState(t_us, t_us, phi, psi, theta, wx, wy, 0.0 * zero_tail))[0]
    cmd_raw = autopilot_codec().encode(SwingCommand(1, t_us, phi * 100, 0.0, zero_tail * wy))[0]
    for raw in (state_raw, cmd_raw):
        fast = plant_codec().decode_datagram(raw) if raw is cmd_raw else autopilot_codec().decode_datagram(raw)
        slow = plant_codec().decode_stream(raw) if raw is cmd_raw else autopilot_codec().decode_stream(raw)
        assert fast == slow


@settings(max_examples=200)
@given(st.integers(0, 2**40), angles, angles, angles, rates, st.floats(-FULL_SCALE, FULL_SCALE),
       st.integers(0, 255))
def test_fast_encoder_writes_the_bytes_pymavlink_writes(t_us, phi, psi, theta, w, d, seq):
    """Byte for byte against pymavlink's own pack, zero-truncation and sequence included."""
    from protocols.quaternion import euler_to_quaternion

    plant, ap = plant_codec(), autopilot_codec()
    plant._encoder.seq = ap._encoder.seq = seq
    ref = reference_dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    ref.seq = seq
    q = euler_to_quaternion(phi, psi, theta)
    expected = ref.hil_state_quaternion_encode(t_us, q, w, 0.0, -w, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(ref)
    assert plant.encode(VehicleState(0, t_us, phi, psi, theta, w, -w, 0.0))[0] == bytes(expected)
    ref2 = reference_dialect.MAVLink(None, srcSystem=2, srcComponent=1)
    ref2.seq = seq
    controls = [d / FULL_SCALE, 0.0, 0.5] + [0.0] * 12 + [7e-6]
    expected = ref2.hil_actuator_controls_encode(t_us, controls, reference_dialect.MAV_MODE_FLAG_HIL_ENABLED,
                                                 0).pack(ref2)
    assert ap.encode(SwingCommand(0, t_us, d, 0.0, 0.5 * FULL_SCALE, 7))[0] == bytes(expected)


def test_a_rogue_with_the_plants_ids_elsewhere_does_not_make_the_plants_packets_look_repeated():
    """Found by hil conformance: the packet sequence was tracked per (system, component) only,
    so a rogue plant on another port, sending first, made the real plant's first packets
    'duplicate' at the autopilot. It is tracked per source address too."""
    from protocols.mavlink_codec import MavlinkCodec
    from protocols.messages import Health, Heartbeat, Mode, Node

    autopilot = MavlinkCodec(Node.AUTOPILOT)
    rogue, plant = MavlinkCodec(Node.PLANT), MavlinkCodec(Node.PLANT)
    beat = Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK)
    autopilot.rx_address = ("127.0.0.1", 40000)
    for _ in range(4):
        assert isinstance(autopilot.decode_datagram(rogue.encode(beat)[0])[0], Heartbeat)
    autopilot.rx_address = ("127.0.0.1", 14560)
    got = [autopilot.decode_datagram(plant.encode(beat)[0])[0] for _ in range(4)]
    assert all(isinstance(g, Heartbeat) for g in got), got


def test_tx_sequence_is_the_seq_of_the_next_packet_on_either_path_and_wraps():
    codec = plant_codec()
    codec.tx_sequence = 257
    assert codec.tx_sequence == 1
    heartbeat = codec.encode(Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK))[0]  # pymavlink packs it
    state = codec.encode(VehicleState(0, 0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))[0]  # the fast path
    parser = reference_dialect.MAVLink(None)
    assert [parser.decode(bytearray(raw)).get_seq() for raw in (heartbeat, state)] == [1, 2]
    assert codec.tx_sequence == 3
