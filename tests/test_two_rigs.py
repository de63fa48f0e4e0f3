"""Two rigs on one machine: a plant's port is its own; time in failsafe is always said."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from dataclasses import replace

import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from logs.recorder import Recorder
from logs.recording import read_recording
from plant_server.scenario import load_scenario
from plant_server.server import PlantServer, ServerConfig
from protocols.memory import MemoryLink

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def held_port():
    """A UDP port on 127.0.0.1 held the way pymavlink's udpin holds one (SO_REUSEADDR)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", 0))
    yield s.getsockname()[1]
    s.close()


@pytest.mark.parametrize("argv", [["-m", "hil.cli", "rehearse", "--duration-s", "0.2", "--port", "PORT"],
                                  ["-m", "plant_server.cli", "--mavlink", "udpin:127.0.0.1:PORT", "--wait-s", "1"]])
def test_a_port_another_process_holds_is_refused_in_one_line(tmp_path, held_port, argv):
    argv = [a.replace("PORT", str(held_port)) for a in argv]
    p = subprocess.run([sys.executable, *argv, *(["--out", str(tmp_path / "x.mcap")] if "hil.cli" in argv else [])],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and f"UDP port {held_port}" in lines[0] and "held by another process" in lines[0]


def test_failsafe_time_is_flagged_in_the_summary_and_the_review_without_changing_the_exit(tmp_path):
    scenario = replace(load_scenario("paper-nominal"), duration_s=0.4)
    plant_link, ap_link = MemoryLink.pair()
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=30))
    answer = node._answer
    node._answer = lambda state: None if 100 <= state.seq < 140 else answer(state)  # 40 states unanswered
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    out = tmp_path / "run.mcap"
    import json

    recorder = Recorder(out, {"scenario": {"json": json.dumps(scenario.to_dict())}, "run": {"label.controller": "pd"}})
    summary = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep", command_timeout_s=0.02),
                          recorder).run()
    recorder.close()
    t.join(30)
    assert summary["outcome"] == "completed" and 0 < summary["failsafe_steps"] < 0.5 * summary["steps"]
    assert not summary["warnings"]  # below the degraded threshold: the exit stays 0
    share = 100 * summary["failsafe_steps"] / summary["steps"]
    assert summary["flags"] == [f"{summary['failsafe_steps']} of {summary['steps']} steps ({share:.1f} %) "
                                "flown in failsafe"]
    from hil.rig.review import format_review, load

    _, doc = load(out)
    assert doc["flags"] == summary["flags"]
    assert f"flag: {summary['flags'][0]}" in format_review(doc)
    assert read_recording(out).complete


def _has_af_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False


@pytest.mark.skipif(_has_af_can(), reason="this kernel has SocketCAN: nothing to refuse")
@pytest.mark.parametrize("argv", [["-m", "plant_server.cli", "--transport", "can", "--wait-s", "1"],
                                  ["-m", "hil.cli", "rehearse", "--transport", "can", "--duration-s", "0.1"]])
def test_without_socketcan_the_can_transport_says_so_and_names_the_routes(tmp_path, argv):
    p = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no SocketCAN" in lines[0] and "tools/vcan-vm" in lines[0], p.stderr
    assert "Address family not supported" not in p.stderr
