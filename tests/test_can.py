"""CAN mapping: the DBC, cantools as independent reader, E2E integrity, assembly, bad input."""

from __future__ import annotations

import itertools
import math
from importlib import resources

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.can_codec import CAN_FRAME, CanCodec, pack_frame, unpack_frame
from protocols.can_link import CanLink, bus_config
from protocols.e2e import CounterCheck, crc8_autosar, frame_crc
from protocols.link import Ignored, Rejection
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

ANGLE_RES, RATE_RES, DEFLECTION_RES, REF_RES = 2.0**-17, 2.0**-13, 2.0**-10, 2.0**-13


def strict_db():
    path = resources.files("protocols") / "hil.dbc"
    return cantools.database.load_file(str(path), strict=True)


def plant() -> CanCodec:
    c = CanCodec(Node.PLANT)
    c.rate_hz, c.swing_full_scale_rad = 1000.0, 400.0
    return c


def autopilot() -> CanCodec:
    c = CanCodec(Node.AUTOPILOT)
    c.rate_hz, c.swing_full_scale_rad = 1000.0, 400.0
    return c


def accepted(items):
    return [i for i in items if not isinstance(i, (Rejection, Ignored))]


def feed(codec, frames):
    out = []
    for f in frames:
        out += codec.decode(f)
    return out


def crc8_bitwise(data: bytes, poly: int = 0x2F) -> int:
    """Reference CRC-8 (init 0xFF, xor-out 0xFF), bit by bit from the catalogue definition."""
    crc = 0xFF
    for byte in data:
        for i in range(7, -1, -1):
            bit = ((byte >> i) & 1) ^ (crc >> 7)
            crc = ((crc << 1) & 0xFF) ^ (poly if bit else 0)
    return crc ^ 0xFF


def test_crc_matches_catalogue_and_bitwise_reference():
    assert crc8_autosar(b"123456789") == 0xDF  # the catalogue check value of CRC-8/AUTOSAR
    assert crc8_bitwise(b"123456789", 0x1D) == 0x4B  # and of CRC-8/SAE-J1850: the reference is right
    for data in (b"", b"\x00", bytes(range(50)), b"\xff" * 9):
        assert crc8_autosar(data) == crc8_bitwise(data)


def test_dbc_loads_strictly_and_has_the_contract():
    db = strict_db()
    names = {m.name for m in db.messages}
    assert names == {"PLANT_ATTITUDE", "PLANT_ROLL", "PLANT_RATES", "AP_SWING_A", "AP_SWING_B", "PLANT_GUIDANCE",
                     "PLANT_STATUS", "PLANT_COUNTERS", "AP_STATUS", "AP_COUNTERS"}
    for m in db.messages:
        assert m.length == 8 and not m.is_extended_frame
        assert m.get_signal_by_name("CRC").start == 0 and m.get_signal_by_name("Counter").length == 4


@settings(max_examples=200)
@given(st.integers(0, 10**6), *[st.floats(-3.1, 3.1)] * 3, *[st.floats(-63.0, 63.0)] * 3)
def test_state_round_trip_within_resolution_and_cantools_agrees(seq, phi, psi, theta, wx, wy, wz):
    frames = plant().encode(VehicleState(seq, 0, phi, psi, theta, wx, wy, wz))
    rx = autopilot()
    rx._full_seq = seq - (seq % 256) if seq >= 256 else None  # as if it had followed the stream
    [out] = accepted(feed(rx, frames))
    assert out.seq == seq and out.sim_time_us == seq * 1000
    for a, b in ((out.phi_rad, phi), (out.psi_rad, psi), (out.theta_rad, theta)):
        assert abs(a - b) <= ANGLE_RES / 2 + 1e-12
    for a, b in ((out.w_x_rad_s, wx), (out.w_y_rad_s, wy), (out.w_z_rad_s, wz)):
        assert abs(a - b) <= RATE_RES / 2 + 1e-12
    db = strict_db()
    decoded = {}
    for raw in frames:
        can_id, length, data = unpack_frame(raw)
        assert length == 8 and data[0] == crc8_bitwise(bytes((can_id & 0xFF, can_id >> 8)) + data[1:])
        decoded |= db.decode_message(can_id, data)
    assert decoded["Theta"] == out.theta_rad and decoded["WZ"] == out.w_z_rad_s and decoded["Seq"] == seq % 256


@settings(max_examples=200)
@given(*[st.floats(-500.0, 500.0)] * 3, st.integers(0, 10**6))
def test_command_round_trip_within_resolution(d1, d2, d3, compute_us):
    p = plant()
    p.encode(VehicleState(41, 41000, 0, 0, 0, 0, 0, 0))
    frames = autopilot().encode(SwingCommand(41, 41000, d1, d2, d3, compute_us))
    [out] = accepted(feed(p, frames))
    assert out.state_seq == 41 and out.compute_time_us == compute_us
    for a, b in zip(out.deltas_rad, (d1, d2, d3)):
        assert abs(a - b) <= DEFLECTION_RES / 2 + 1e-12


def test_guidance_status_counters_round_trip():
    p, ap = plant(), autopilot()
    [g] = accepted(ap.decode(p.encode(Guidance(1.0, 0.75, -0.5))[0]))
    assert g == Guidance(1.0, 0.75, -0.5)  # exact: binary fractions
    fresh = CanCodec(Node.AUTOPILOT)
    beat, ann = accepted(fresh.decode(p.encode(PlantAnnouncement(400.0, 1000.0))[0]))
    assert beat.node is Node.PLANT and ann == PlantAnnouncement(400.0, 1000.0)
    assert fresh.rate_hz == 1000.0 and fresh.swing_full_scale_rad == 400.0
    [hb] = accepted(p.decode(ap.encode(Heartbeat(Node.AUTOPILOT, Mode.FAILSAFE, Health.DEGRADED))[0]))
    assert hb == Heartbeat(Node.AUTOPILOT, Mode.FAILSAFE, Health.DEGRADED)
    [c] = accepted(p.decode(ap.encode(Counters(Node.AUTOPILOT, 70000, 2, 3))[0]))
    assert c == Counters(Node.AUTOPILOT, 70000 & 0xFFFF, 2, 3)


def _state_frames(n=1):
    p = plant()
    return [p.encode(VehicleState(k, k * 1000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0)) for k in range(n)]


def _flip(raw: bytes, *bits: int) -> bytes:
    can_id, _length, data = unpack_frame(raw)
    data = bytearray(data)
    for b in bits:
        data[b // 8] ^= 1 << (b % 8)
    return pack_frame(can_id, bytes(data))


def test_every_single_bit_flip_of_every_frame_kind_is_detected():
    p, ap = plant(), autopilot()
    p.encode(VehicleState(0, 0, 0, 0, 0, 0, 0, 0))
    frames = (_state_frames(1)[0] + ap.encode(SwingCommand(0, 0, 1.0, 2.0, 3.0))
              + p.encode(Guidance(1, 0, 0)) + p.encode(PlantAnnouncement(400.0, 1000.0))
              + ap.encode(Heartbeat(Node.AUTOPILOT, Mode.RUNNING, Health.OK)))
    for raw in frames:
        receiver = CanCodec(None)
        for bit in range(64):
            items = receiver.decode(_flip(raw, bit))
            assert [i.reason for i in items] == ["bad_crc"], (hex(unpack_frame(raw)[0]), bit)


def test_crc_hamming_distance_is_four_on_our_frames():
    """All 2- and 3-bit errors over the 80 protected bits (data id + frame) are detected."""
    raw = _state_frames(1)[0][0]
    can_id, _, data = unpack_frame(raw)
    word = int.from_bytes(bytes((can_id & 0xFF, can_id >> 8)) + data, "little")

    def detected(w: int) -> bool:
        b = w.to_bytes(10, "little")
        return b[2] != crc8_bitwise(b[:2] + b[3:])

    assert not detected(word)
    for k in (1, 2, 3):
        for bits in itertools.combinations(range(80), k):
            flipped = word
            for bit in bits:
                flipped ^= 1 << bit
            assert detected(flipped), bits


def test_sae_j1850_polynomial_would_miss_three_bit_errors():
    """Why not profile 1's 0x1D: some 3-bit error in our frame size goes unseen."""
    payload = bytes(9)
    good = crc8_bitwise(payload, 0x1D)
    word = int.from_bytes(payload + bytes((good,)), "big")
    misses = 0
    for bits in itertools.combinations(range(80), 3):
        w = word
        for bit in bits:
            w ^= 1 << bit
        b = w.to_bytes(10, "big")
        misses += b[9] == crc8_bitwise(b[:9], 0x1D)
    assert misses > 0


def test_corrupted_id_into_another_valid_id_fails_crc():
    raw = _state_frames(1)[0][0]  # 0x100
    _, _, data = unpack_frame(raw)
    [out] = CanCodec(None).decode(pack_frame(0x101, data))
    assert out.reason == "bad_crc"


def test_counter_repeated_stale_lost_and_resync():
    c = CounterCheck()
    assert c.check(5) == (None, 0)
    assert c.check(5) == ("repeated_counter", 0)
    assert c.check(6) == (None, 0)
    assert c.check(9) == (None, 2)  # two frames lost
    assert c.check(3) == ("stale_counter", 0)  # 10 counts "ahead" = 6 behind
    for _ in range(10):  # a replay of one old frame never resynchronises
        assert c.check(4) == ("stale_counter", 0)
    # a restarted sender (counters advancing by one) is followed from its third frame
    assert c.check(1) == ("stale_counter", 0) and c.check(2) == ("stale_counter", 0)
    assert c.check(3) == (None, 0) and c.check(4) == (None, 0)


def test_replayed_and_stale_frames_rejected_by_receiver():
    frames = _state_frames(3)
    ap = autopilot()
    assert accepted(feed(ap, frames[0]))
    assert [i.reason for i in ap.decode(frames[0][0])] == ["repeated_counter"]
    assert accepted(feed(ap, frames[1] + frames[2]))
    assert [i.reason for i in ap.decode(frames[0][1])] == ["stale_counter"]


def test_incomplete_sample_is_rejected_and_next_one_accepted():
    f = _state_frames(2)
    ap = autopilot()
    items = feed(ap, [f[0][0], f[0][1], f[1][0], f[1][1], f[1][2]])  # sample 0 loses its rates frame
    assert [i.reason for i in items if isinstance(i, Rejection)] == ["incomplete_sample"]
    [state] = accepted(items)
    assert state.seq == 1


def test_unknown_id_wrong_length_extended_error_and_malformed():
    ap = autopilot()
    frame = _state_frames(1)[0][0]
    can_id, _, data = unpack_frame(frame)
    assert ap.decode(pack_frame(0x7FF, data))[0].reason == "unknown_id"
    assert ap.decode(pack_frame(0x100 | 0x80000000, data))[0].reason == "unknown_id"
    assert ap.decode(pack_frame(0x20000004, bytes(8)))[0].reason == "error_frame"
    assert ap.decode(CAN_FRAME.pack(can_id, 5, data))[0].reason == "wrong_length"
    assert ap.decode(frame[:10])[0].reason == "malformed"
    assert ap.decode(frame + b"\0")[0].reason == "malformed"
    assert plant().decode(frame)[0].reason == "unexpected_sender"


def test_out_of_range_and_non_finite_values():
    db = strict_db()
    status = db.get_message_by_name("PLANT_STATUS")

    def status_frame(**signals):
        data = bytearray(status.encode({"CRC": 0, "Counter": 0, "Mode": 2, "Health": 0, "RateHz": 1000,
                                        "SwingFullScale": 400.0, **signals}, strict=False))
        data[0] = frame_crc(status.frame_id, bytes(data))
        return pack_frame(status.frame_id, bytes(data))

    assert CanCodec(Node.AUTOPILOT).decode(status_frame(Health=7))[0].reason == "out_of_range"
    assert CanCodec(Node.AUTOPILOT).decode(status_frame(SwingFullScale=math.nan))[0].reason == "non_finite"
    assert CanCodec(Node.AUTOPILOT).decode(status_frame(SwingFullScale=-1.0))[0].reason == "out_of_range"


def test_wire_range_clipping_is_flagged_and_angles_wrap():
    [out] = accepted(feed(autopilot(), plant().encode(VehicleState(0, 0, 2 * math.pi + 0.1, 0, 0, 100.0, 0, 0))))
    assert out.phi_rad == pytest.approx(0.1, abs=ANGLE_RES)
    assert out.w_x_rad_s == pytest.approx(64.0, abs=RATE_RES) and out.flags & 8


@settings(max_examples=300)
@given(st.binary(min_size=0, max_size=40))
def test_random_units_never_raise(data):
    for codec in (plant(), autopilot(), CanCodec(None)):
        for item in codec.decode(data):
            assert isinstance(item, (Rejection, Ignored)) or hasattr(item, "__dataclass_fields__")


@settings(max_examples=300)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.integers(0, 15))
def test_random_frames_never_raise(can_id, data, dlc):
    raw = CAN_FRAME.pack(can_id, dlc, data.ljust(8, b"\0"))
    for codec in (plant(), autopilot()):
        items = codec.decode(raw)  # never raises; a first frame of a sample may make nothing yet
        assert all(isinstance(i, (Rejection, Ignored)) or hasattr(i, "__dataclass_fields__") for i in items)


def test_bus_config_follows_python_can(monkeypatch):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setattr(can, "rc", {})
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    cfg = bus_config()
    assert cfg["interface"] == "socketcan" and cfg["channel"] == "vcan0"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench")
    assert (bus_config()["interface"], bus_config()["channel"]) == ("virtual", "bench")
    assert bus_config(channel="vcan1")["channel"] == "vcan1"


@pytest.mark.timeout(30)
def test_links_over_python_can_virtual_bus():
    with CanLink(Node.PLANT, interface="virtual", channel="test-links") as p, \
            CanLink(Node.AUTOPILOT, interface="virtual", channel="test-links") as ap, \
            CanLink(None, interface="virtual", channel="test-links") as mon:
        p.announce(400.0, 1000.0)
        p.send(PlantAnnouncement(400.0, 1000.0))
        assert isinstance(ap.recv(2.0).message, Heartbeat)
        assert isinstance(ap.recv(2.0).message, PlantAnnouncement)
        t_sent = p.send(VehicleState(300, 300_000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0))
        st_rx = ap.recv(2.0)
        assert st_rx.message.theta_rad == pytest.approx(0.3, abs=ANGLE_RES) and st_rx.rx_time_ns > t_sent
        ap.send(SwingCommand(st_rx.message.seq, st_rx.message.sim_time_us, 357.0, 0.0, -1.0))
        cmd = p.recv(2.0).message
        assert (cmd.state_seq, cmd.state_time_us) == (300, 300_000)  # resolved from the 8-bit echo
        assert cmd.delta_theta_rad == pytest.approx(357.0, abs=DEFLECTION_RES)
        ap.send(SwingCommand(st_rx.message.seq, st_rx.message.sim_time_us, 450.0, 0.0, 0.0))
        assert p.recv(0.3) is None and p.counters.rejected["out_of_range"] == 1  # beyond the announced scale
        ap.bus.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
        assert p.recv(0.3) is None and p.counters.rejected["unknown_id"] == 1
        seen = []
        while (m := mon.recv(0.2)) is not None:
            seen.append(type(m.message).__name__)
        # A bus logger sees both commands: it records, the plant enforces its full scale.
        assert seen.count("SwingCommand") == 2 and "VehicleState" in seen
        assert mon.counters.rejected == {"unknown_id": 1}  # the stray 0x555 frame
        assert mon.counters.rx_units == 1 + 3 + 2 + 2 + 1
        assert p.counters.tx_units == 3 + 1 and ap.counters.tx_units == 2 + 2


def test_command_beyond_wire_range_is_clipped_and_flagged():
    p = plant()
    p.encode(VehicleState(0, 0, 0, 0, 0, 0, 0, 0))
    [out] = accepted(feed(p, autopilot().encode(SwingCommand(0, 0, 900.0, -2.0, 0.0, 2_000_000))))
    assert out.delta_theta_rad == pytest.approx(512.0, abs=DEFLECTION_RES) and out.flags & 2
    assert out.compute_time_us == 2**20 - 1


def test_tx_counters_set_the_alive_counter_the_next_frame_of_each_id_goes_with():
    codec = plant()
    db = strict_db()
    first = codec.encode(Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK))
    frame_id, _, data = unpack_frame(first[0])
    assert codec.tx_counters == {frame_id: db.decode_message(frame_id, data)["Counter"]}
    codec.tx_counters = {frame_id: 20}  # held modulo the counter's 16
    assert codec.tx_counters == {frame_id: 4}
    frame_id_again, _, data = unpack_frame(codec.encode(Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK))[0])
    assert frame_id_again == frame_id and db.decode_message(frame_id, data)["Counter"] == 5
