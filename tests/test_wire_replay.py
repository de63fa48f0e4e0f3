"""`hil replay`: a recorded flight's states sent to an autopilot build over MAVLink, its answers
compared with the recorded commands (the Python autopilot against its own recording passes
with no difference at all; a gain changed by 1e-4 fails at the T-0 state)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.recorder import McapSink
from protocols.link import WireRecord
from protocols.memory import encode_json
from protocols.messages import VehicleState

REPO = Path(__file__).resolve().parents[1]
AUTOPILOT = f"{sys.executable} -m autopilot.cli --quiet"
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from hil.rig.processes import free_udp_port

    out = tmp_path_factory.mktemp("replay") / "run.mcap"
    res = run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "pd", str(out), free_udp_port(),
                                  duration_s=0.5, countdown_s=0.1, quiet=True))
    assert res["exit_status"] == {"plant": 0, "autopilot": 0}
    return out


def hil_replay(recording: Path, autopilot: str, port: int, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(recording), "--autopilot", autopilot,
                           "--port", str(port), *extra], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_the_autopilot_replays_its_own_recording_exactly(recording, free_udp_port):
    p = hil_replay(recording, AUTOPILOT, free_udp_port, "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["passed"] and doc["states"] == 601 and doc["answered"] == 601  # 100 countdown + 501
    assert doc["max_difference_rad"] == {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}


def test_a_gain_changed_by_1e_4_fails_and_names_the_first_diverging_state(recording, free_udp_port, tmp_path):
    config = tmp_path / "kp.toml"
    config.write_text("[pd]\nkp = 5.8401\n", encoding="utf-8")
    p = hil_replay(recording, f"{AUTOPILOT} --config {config}", free_udp_port)
    assert p.returncode == 1, p.stdout + p.stderr
    # The countdown rests at zero error, so the first difference is at T-0: kp x 1e-4 x the 1 rad step
    # (yaw steps by 0.75 rad too), beyond two float32 steps of the 400 rad full scale.
    assert "FAIL: first diverging state 0 " in p.stdout


def test_bad_input_is_one_line_and_exit_2(recording, free_udp_port, tmp_path):
    empty = tmp_path / "no-commands.mcap"
    sink = McapSink(empty, 0.5)
    sink.handle(("meta", {"run": {"role": "plant-server", "mode": "lockstep", "transport": "mavlink",
                                  "rate_hz": "1000.0"},
                          "scenario": {"json": json.dumps({"name": "x", "run": {"rate_hz": 1000.0}}), "name": "x"}}))
    state = VehicleState(0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    sink.wire(WireRecord("tx", 1, "memory", (encode_json(state),), (state,)))
    sink.finish()
    for path, command, says in ((tmp_path / "missing.mcap", AUTOPILOT, "no such file"),
                                (empty, AUTOPILOT, "no commands"),
                                (recording, "/nonexistent/autopilot", "does not start"),
                                (recording, f"{sys.executable} -c 'raise SystemExit(3)'", "exited with status 3")):
        p = hil_replay(path, command, free_udp_port)
        assert p.returncode == 2, (says, p.stdout, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and says in lines[0], p.stderr
