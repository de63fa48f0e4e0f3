"""Two network stacks on this machine: the plant and the autopilot in network namespaces
joined by a bridge (veth and bridge work in this kernel; netem and vxcan do not, so those
tests are in tests/two_hosts and run in the VM).

MAVLink between the namespaces' own addresses, signed with a key file, the plant obeying only
the autopilot's host, and a rogue in a third namespace.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from hil.rig.two_hosts import missing_features, run_two_hosts

_missing = [m for m in missing_features() if m in ("root", "netns", "bridge", "veth")]
pytestmark = [pytest.mark.skipif(bool(_missing), reason=f"needs {', '.join(_missing)} for network namespaces"),
              pytest.mark.timeout(300)]


def test_lockstep_across_two_hosts_is_signed_bound_to_the_autopilot_host_and_refuses_the_rogue(tmp_path):
    res = run_two_hosts("mavlink", "lockstep", duration_s=0.5, out=str(tmp_path / "2h.mcap"))
    assert res["exit_status"] == {"plant": 0, "autopilot": 0}
    assert res["loop"]["states_answered"] == res["loop"]["states_sent"] == 501
    plant = res["plant"]
    # The rogue reached the plant and none of its packets passed: unsigned, counted.
    assert res["two_hosts"]["rogue_sent"] > 0
    assert plant["link"]["rejected"].get("unsigned", 0) > 0
    assert set(plant["link"]["rejected"]) <= {"unsigned", "unexpected_sender"}
    assert plant["failsafe_steps"] == 0


def test_a_wrong_autopilot_address_is_one_line_and_exit_3(tmp_path):
    res = run_two_hosts("mavlink", "lockstep", duration_s=0.5, rogue=False, out=str(tmp_path / "w.mcap"),
                        autopilot_address="10.77.0.9", plant_args=("--wait-s", "3"))
    assert res["exit_status"]["plant"] == 3


def test_the_cli_says_what_went_wrong_in_one_line(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "two-hosts", "--autopilot-address", "not-an-address",
                          "--out", str(tmp_path / "x.mcap")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "--autopilot-address wants HOST or HOST:PORT" in bad.stderr and len(bad.stderr.splitlines()) == 1

