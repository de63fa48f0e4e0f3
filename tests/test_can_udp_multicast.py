"""CAN without SocketCAN: python-can's udp_multicast interface, natively.

The multicast traffic stays inside a network namespace each test makes (only loopback, with a
multicast route on it), so nothing leaves the machine and the group's port is the test's own.
The bus hands every node its own frames back; a node must drop those (matched on the whole
frame it wrote) and still count a stranger that uses its CAN id.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal

REPO = Path(__file__).resolve().parents[1]
GROUP = "239.74.163.2"  # python-can's IPv4 default group
NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
METRIC_TOLERANCE = 5e-3  # DBC quantisation, as in tests/vcan

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None,
                       reason="needs root and unshare(1) to make a private network namespace"),
    pytest.mark.timeout(300),
]


def _in_private_network(argv: list[str], timeout_s: float = 240) -> subprocess.CompletedProcess:
    script = f'{NETNS_SETUP} && exec "$@"'
    return subprocess.run(["unshare", "--net", "sh", "-c", script, "sh", *argv], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout_s)


def test_two_process_lockstep_over_udp_multicast_drops_own_frames_and_matches_mavlink(tmp_path):
    out = tmp_path / "mc.mcap"
    res = _in_private_network([sys.executable, "-m", "hil.cli", "rehearse", "--scenario", "paper-nominal",
                               "--transport", "can", "--can-interface", "udp_multicast", "--can-channel", GROUP,
                               "--mode", "lockstep", "--duration-s", "1.0", "--out", str(out), "--json"])
    assert res.returncode == 0, res.stderr[-2000:]
    can_res = json.loads(res.stdout)
    assert can_res["loop"]["states_answered"] == 1001 and can_res["loop"]["rejected"] == {}
    for node in ("plant", "autopilot"):
        link = can_res[node]["link"]
        assert link["rejected"] == {}, (node, link)
        # Every frame a node wrote came back to it once (bar the last few in flight at the stop).
        assert 0 <= link["tx_units"] - link["ignored"]["own_echo"] <= 5, (node, link)
    mav = run_rehearsal(Rehearsal("paper-nominal", "mavlink", "lockstep", "pd", str(tmp_path / "mav.mcap"),
                                  free_udp_port(), duration_s=1.0, quiet=True))
    for channel, metrics in mav["results"]["pd"].items():
        for name, value in metrics.items():
            other = can_res["results"]["pd"][channel][name]
            assert (other is None) if value is None else abs(other - value) <= METRIC_TOLERANCE, (channel, name)


ROGUE = textwrap.dedent(f"""
    import json, time
    import can
    from protocols.can_link import CanLink
    from protocols.messages import Node, VehicleState

    plant = CanLink(Node.PLANT, interface="udp_multicast", channel="{GROUP}")
    rogue = can.Bus(interface="udp_multicast", channel="{GROUP}")
    plant.send(VehicleState(1, 1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
    sent = [m for m in iter(lambda: rogue.recv(2.0), None)]  # the plant's frames, as the bus carried them
    assert sent, "the rogue heard nothing"
    # The plant's own id with other data, then an exact replay of a frame the plant wrote.
    forged = sent[0]
    rogue.send(can.Message(arbitration_id=forged.arbitration_id, data=bytes(b ^ 0x55 for b in forged.data),
                           is_extended_id=forged.is_extended_id))
    rogue.send(can.Message(arbitration_id=forged.arbitration_id, data=forged.data,
                           is_extended_id=forged.is_extended_id))
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and plant.counters.rx_units < len(sent) + 2:
        plant.recv(0.2)
    print(json.dumps({{"frames": len(sent), "counters": plant.counters.as_dict()}}))
    plant.close(); rogue.shutdown()
""")


def test_a_stranger_using_the_plants_id_is_counted_while_its_own_echo_is_dropped():
    res = _in_private_network([sys.executable, "-c", ROGUE])
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout)
    counters = out["counters"]
    assert counters["ignored"] == {"own_echo": out["frames"]}
    # Neither the altered frame nor the replay of an already returned one passes as the plant's own.
    assert counters["rejected"] == {"unexpected_sender": 2}, counters
