"""Who may command the plant: the MAVLink peer binding, in-process, over UDP and in a
two-process rehearsal with a rogue client beside the real autopilot."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from hil.cli import main as hil_main
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.recording import read_recording
from protocols.mavlink_link import MavlinkLink
from protocols.messages import Guidance, Health, Heartbeat, Mode, Node, PlantAnnouncement, SwingCommand, VehicleState
from protocols.peer_binding import Peer, PeerBinding, parse_address

BEAT = Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK)
CMD = SwingCommand(0, 0, 0.1, 0.0, 0.0)


def test_first_heartbeat_binds_and_others_are_refused():
    b = PeerBinding(own_system_id=1)
    ap, rogue = Peer(2, 1, ("127.0.0.1", 5000)), Peer(77, 1, ("127.0.0.1", 6000))
    assert b.admit(ap, CMD).reason == "unexpected_sender"  # nothing bound yet: no one commands
    assert b.admit(ap, BEAT) is None and b.peer == ap
    assert b.admit(ap, CMD) is None
    for msg in (BEAT, CMD, Guidance(0, 0, 0)):
        assert b.admit(rogue, msg).reason == "unexpected_sender"
    assert b.peer == ap


def test_restarted_autopilot_rebinds_on_its_heartbeat_only():
    b = PeerBinding(own_system_id=1)
    old, new = Peer(2, 1, ("127.0.0.1", 5000)), Peer(2, 1, ("127.0.0.1", 5001))
    b.admit(old, BEAT)
    assert b.admit(new, CMD).reason == "unexpected_sender"  # a command is no handshake
    assert b.admit(new, BEAT) is None and b.peer == new and b.rebinds == 1
    assert b.admit(old, CMD).reason == "unexpected_sender"


@pytest.mark.parametrize(("binding", "sender", "why"), [
    (PeerBinding(1), Peer(1, 1, ("127.0.0.1", 5000)), "own"),
    (PeerBinding(1, expect_system_id=2), Peer(3, 1, ("127.0.0.1", 5000)), "expected system id 2"),
    (PeerBinding(1, expect_address=("127.0.0.1", 7000)), Peer(2, 1, ("127.0.0.1", 5000)), "expected address"),
])
def test_heartbeats_that_cannot_bind_are_named(binding, sender, why):
    assert binding.admit(sender, BEAT).reason == "unexpected_sender"
    assert binding.peer is None and why in binding.report()


def test_a_ground_station_never_binds_and_a_fixed_address_never_rebinds():
    b = PeerBinding(1, expect_address=("127.0.0.1", 5000))
    assert b.admit(Peer(255, 190, ("127.0.0.1", 5000)), BEAT, mav_type=mavlink2.MAV_TYPE_GCS) is not None
    assert b.admit(Peer(2, 1, ("127.0.0.1", 5000)), BEAT, mav_type=mavlink2.MAV_TYPE_GENERIC) is None
    assert b.admit(Peer(2, 1, ("127.0.0.1", 5001)), BEAT).reason == "unexpected_sender"


def test_a_host_alone_binds_any_port_of_it_and_rebinds_a_restarted_autopilot():
    b = PeerBinding(1, expect_address=("10.77.0.2", None))
    assert b.admit(Peer(2, 1, ("10.77.0.3", 40000)), BEAT).reason == "unexpected_sender"  # another host
    assert b.admit(Peer(2, 1, ("10.77.0.2", 40000)), BEAT) is None
    assert b.admit(Peer(2, 1, ("10.77.0.2", 40001)), BEAT) is None and b.rebinds == 1  # restarted: new port
    assert b.admit(Peer(2, 1, ("10.77.0.2", 40000)), CMD).reason == "unexpected_sender"  # the old port


@pytest.mark.parametrize("text, expected", [("10.77.0.2", ("10.77.0.2", None)), ("10.77.0.2:5000", ("10.77.0.2", 5000)),
                                            ("::1", ("::1", None))])
def test_autopilot_address_takes_a_host_or_host_and_port(text, expected):
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["", "host.example", "10.77.0.2:0", "10.77.0.2:99999", "10.77.0.2:x"])
def test_a_bad_autopilot_address_is_refused(text):
    with pytest.raises(ValueError, match="HOST or HOST:PORT"):
        parse_address(text)


def _client(port: int, system_id: int):
    """A plain pymavlink endpoint, as any other program on the host would open one, speaking
    MAVLink 2 from its first packet (pymavlink starts in 1 and restarts its sequence at 0
    when it switches, which the plant counts as one duplicate)."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id, source_component=1)
    conn.first_byte = False
    conn.mav = mavlink2.MAVLink(conn, srcSystem=system_id, srcComponent=1)
    conn.mav.robust_parsing = True
    return conn


def _recv_until(link: MavlinkLink, kind: type, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = link.recv(0.1)
        if got is not None and isinstance(got.message, kind):
            return got.message
    raise AssertionError(f"no {kind.__name__} within {timeout_s} s")


@pytest.mark.timeout(30)
def test_plant_over_udp_sends_to_the_bound_peer_only_and_refuses_the_rest(free_udp_port):
    """A generic pymavlink heartbeat binds; a second client gets no states and its finite
    commands are refused as unexpected_sender."""
    with MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{free_udp_port}") as plant:
        plant.announce(0.2, 1000.0)
        ap, rogue = _client(free_udp_port, 1 + 1), _client(free_udp_port, 77)
        try:
            ap.mav.heartbeat_send(mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                  mavlink2.MAV_STATE_STANDBY)
            beat = _recv_until(plant, Heartbeat)
            assert beat.node is Node.AUTOPILOT and beat.mode is Mode.WAITING  # from system_status
            assert plant.binding.peer.system_id == 2
            rogue.mav.heartbeat_send(mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                     mavlink2.MAV_STATE_ACTIVE)
            plant.send(VehicleState(0, 0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0))
            got = ap.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=5)
            assert got is not None and got.time_usec == 0
            assert rogue.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.5) is None
            for _ in range(5):
                rogue.mav.hil_actuator_controls_send(0, [0.9] + [0.0] * 15, 0, 0)
            ap.mav.hil_actuator_controls_send(0, [0.5] + [0.0] * 15, 0, 0)
            cmd = _recv_until(plant, SwingCommand)
            assert cmd.delta_theta_rad == pytest.approx(0.1)  # the bound peer's 0.5 of full scale
            assert plant.recv(0.3) is None
            assert plant.counters.rejected["unexpected_sender"] == 1 + 5  # its heartbeat and commands
            assert plant.counters.received["SwingCommand"] == 1
        finally:
            ap.close()
            rogue.close()


@pytest.mark.timeout(30)
def test_autopilot_takes_states_and_guidance_from_its_plant_only(free_udp_port):
    with MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{free_udp_port}") as plant, \
            MavlinkLink(Node.AUTOPILOT, f"udpout:127.0.0.1:{free_udp_port}") as ap:
        plant.announce(0.2, 1000.0)
        ap.send(BEAT)
        _recv_until(plant, Heartbeat)
        forger = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=9)
        try:
            # The forger writes to the autopilot's own port, as a plant would.
            port = ap.conn.port.getsockname()[1]
            forger.port.sendto(mavlink2.MAVLink(None, 9, 1).heartbeat_encode(
                mavlink2.MAV_TYPE_ROCKET, mavlink2.MAV_AUTOPILOT_INVALID, 0, 1, 0).pack(mavlink2.MAVLink(None, 9, 1)),
                ("127.0.0.1", port))
            assert ap.recv(0.5) is None and ap.counters.rejected["unexpected_sender"] == 1
            plant.send(Heartbeat(Node.PLANT, Mode.WAITING, Health.OK))
            assert isinstance(_recv_until(ap, Heartbeat), Heartbeat)
            plant.send(PlantAnnouncement(0.2, 1000.0))
            plant.send(Guidance(1.0, 0.0, 0.0))
            assert _recv_until(ap, Guidance).pitch_rad == pytest.approx(1.0, abs=1e-6)
        finally:
            forger.close()


class Rogue(threading.Thread):
    """The issue's attacker: heartbeats as system 77, answers every state it gets with a
    finite full-ish deflection, and sprays commands for states it guesses."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.conn = _client(port, 77)
        self.stop = threading.Event()
        self.states_seen = 0
        self.sent = 0

    def run(self) -> None:
        next_beat, k = 0.0, 0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_beat:
                self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                             mavlink2.MAV_STATE_ACTIVE)
                next_beat = now + 0.05
            m = self.conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.002)
            t_us = k * 1000
            if m is not None:
                self.states_seen += 1
                t_us = m.time_usec
            self.conn.mav.hil_actuator_controls_send(t_us, [0.9, -0.9, 0.9] + [0.0] * 13, 0, 0)
            self.sent += 1
            k = (k + 1) % 3001

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.conn.close()


@pytest.mark.timeout(180)
@pytest.mark.parametrize("signing", [False, True])
def test_rogue_client_beside_the_autopilot_changes_nothing(tmp_path, free_udp_port, signing, capsys):
    clean = run_rehearsal(Rehearsal("paper-nominal", "mavlink", "lockstep", "pd", str(tmp_path / "clean.mcap"),
                                    free_udp_port, duration_s=1.0, quiet=True, signing=signing))
    assert clean["exit_status"] == {"plant": 0, "autopilot": 0}
    rogue = Rogue(free_udp_port)
    rogue.start()
    try:
        # The rogue heartbeats from before the plant starts: the operator names the autopilot.
        attacked = run_rehearsal(Rehearsal("paper-nominal", "mavlink", "lockstep", "pd", str(tmp_path / "rogue.mcap"),
                                           free_udp_port, duration_s=1.0, quiet=True, signing=signing,
                                           plant_args=("--autopilot-sysid", "2")))
    finally:
        rogue.close()
    assert attacked["exit_status"] == {"plant": 0, "autopilot": 0}
    assert rogue.sent > 100 and rogue.states_seen == 0
    a, b = read_recording(tmp_path / "clean.mcap"), read_recording(tmp_path / "rogue.mcap")
    assert np.array_equal(a.states["theta_rad"], b.states["theta_rad"])
    assert np.array_equal(a.steps["delta_theta_rad"], b.steps["delta_theta_rad"])
    capsys.readouterr()
    assert hil_main(["review", str(tmp_path / "rogue.mcap"), "--json"]) == 0
    rejected = json.loads(capsys.readouterr().out)["loop"]["rejected"]
    reason = "unsigned" if signing else "unexpected_sender"
    assert rejected.get(reason, 0) > 100, rejected


def test_a_plant_with_a_key_names_the_unsigned_heartbeats_it_refused(free_udp_port):
    """Issue 27: it said "no heartbeat heard at all" while refusing every heartbeat as unsigned."""
    port = free_udp_port
    with MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{port}", signing_key=bytes(range(32))) as plant, \
            MavlinkLink(Node.AUTOPILOT, f"udpout:127.0.0.1:{port}") as ap:
        deadline = time.monotonic() + 10
        while not plant.counters.rejected.get("unsigned") and time.monotonic() < deadline:
            ap.send(BEAT)
            plant.recv(0.05)
        report = plant.unbound_report()
    assert plant.binding.peer is None
    assert "refused as unsigned" in report and "HEARTBEAT" in report, report
    assert "--no-signing" in report and "no heartbeat heard" not in report


def test_plant_server_no_signing_ignores_the_environment_key(monkeypatch, capsys, free_udp_port):
    from plant_server.cli import main as plant_main
    from protocols.config import LinkConfig, open_link

    monkeypatch.setenv("HIL_MAVLINK_KEY", "11" * 32)
    port = free_udp_port
    with open_link(Node.PLANT, LinkConfig(mavlink_url=f"udpin:127.0.0.1:{port}", signing=False)) as link:
        assert link.codec.verifier is None
    with open_link(Node.PLANT, LinkConfig(mavlink_url=f"udpin:127.0.0.1:{port}")) as link:
        assert link.codec.verifier is not None
    assert plant_main(["--no-signing", "--signing-key-file", "/nonexistent", "--mavlink",
                       f"udpin:127.0.0.1:{port}"]) == 2
    assert "contradict" in capsys.readouterr().err
