"""MAVProxy as a real ground station on the autopilot's --gcs link, during a rehearsal: the
parameter list arrives complete even when PARAM_VALUEs are lost (MAVProxy asks for the missing
indices and gets them), and a `param set` of the PD's gain is recorded and acts from the recorded
state on: every command of the run equals the paper's PD law computed by hand with the old gain
before that state and the new one from it, and `hil replay` of the recording against the other
build (the change sent at that state) differs by nothing."""

from __future__ import annotations

import contextlib
import json
import queue
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot.pd import PAPER_KD_S, PAPER_KP
from hil.rig.parameter_client import float32
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.recording import read_recording
from protocols.quaternion import euler_to_quaternion, quaternion_to_euler

REPO = Path(__file__).resolve().parents[1]
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
PARAM_VALUE, PARAM_REQUEST_READ = 22, 20
LOST_INDICES = {3, 7}
pytestmark = pytest.mark.timeout(240)


class Relay:
    """UDP between MAVProxy and the autopilot's --gcs port; loses the first PARAM_VALUE of some
    indices on the way to MAVProxy and notes which indices MAVProxy asks for by PARAM_REQUEST_READ."""

    def __init__(self, autopilot_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.autopilot = ("127.0.0.1", autopilot_port)
        self.ground: tuple[str, int] | None = None
        self.to_lose = set(LOST_INDICES)
        self.asked_for: set[int] = set()
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while self.running:
            try:
                data, sender = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            msgid = int.from_bytes(data[7:10], "little") if data[:1] == b"\xfd" and len(data) > 10 else None
            if sender == self.autopilot:
                if msgid == PARAM_VALUE and len(data) >= 18:
                    index = struct.unpack_from("<H", data, 10 + 6)[0]
                    if index in self.to_lose:
                        self.to_lose.discard(index)
                        continue
                if self.ground is not None:
                    self.sock.sendto(data, self.ground)
            else:
                self.ground = sender
                if msgid == PARAM_REQUEST_READ and len(data) >= 12:
                    self.asked_for.add(struct.unpack_from("<h", data.ljust(30, b"\0"), 10)[0])
                with contextlib.suppress(OSError):  # the autopilot is not listening yet
                    self.sock.sendto(data, self.autopilot)

    def close(self) -> None:
        self.running = False
        self.thread.join(5)
        self.sock.close()


def seen_angles(phi: float, psi: float, theta: float) -> tuple[float, float, float]:
    """(theta, psi, phi) as the autopilot got them: the float32 quaternion of HIL_STATE_QUATERNION."""
    q = struct.unpack("<4f", struct.pack("<4f", *euler_to_quaternion(phi, psi, theta)))
    p, y, t = quaternion_to_euler(q)
    return t, y, p


def hand_pd_commands(run, change_seq: int, kp_new: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seqs, recorded commands, the PD by hand) over the countdown and the flight."""
    fs = float(run.scenario["actuator"]["swing_limit_rad"])
    parts = [run.countdown, run] if run.countdown is not None else [run]
    states = {}
    for part in parts:
        s = part.states
        for i, k in enumerate(s["seq"].tolist()):
            states.setdefault(k, (s["phi_rad"][i], s["psi_rad"][i], s["theta_rad"][i]))
    commands = {}
    for part in parts:
        c = part.commands
        for i, k in enumerate(c["state_seq"].tolist()):
            commands.setdefault(k, (c["delta_theta_rad"][i], c["delta_psi_rad"][i], c["delta_phi_rad"][i]))
    step = tuple(float(v) for v in run.guidance)
    seqs = sorted(commands)
    previous = np.zeros(3)
    dt = 1.0 / float(run.run["rate_hz"])
    hand, recorded = [], []
    for k in seqs:
        reference = np.array(step) if k >= 0 else np.zeros(3)  # paper-nominal's countdown holds the origin
        error = reference - np.array(seen_angles(*states[k]))
        kp = kp_new if k >= change_seq else float32(PAPER_KP)
        u = kp * error + PAPER_KD_S * (error - previous) / dt
        previous = error
        u = np.clip(u, -fs, fs)
        hand.append(u)
        recorded.append(commands[k])
    return np.array(seqs), np.array(recorded), np.array(hand)


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is a test dependency (make test installs it)")
# The Python autopilot flies (the C build answers the same protocol: tests/test_parameters.py; MAVProxy
# against it is a manual check) and the C build replays: both builds in one realtime rehearsal.
@pytest.mark.parametrize("build", ["python"])
def test_mavproxy_lists_and_sets_a_gain_that_acts_from_the_recorded_state(tmp_path, c_autopilot, build):
    gcs_port, plant_port = free_udp_port(), free_udp_port()
    relay = Relay(gcs_port)
    out = tmp_path / "run.mcap"
    results: dict = {}

    gcs = f"udpin:127.0.0.1:{gcs_port}"
    # Each build flies, and the other replays its recording.
    flies, replays = (None, f"{c_autopilot} --quiet") if build == "python" else \
        (f"{c_autopilot} --gcs {gcs} --quiet", f"{sys.executable} -m autopilot.cli --quiet")

    def rehearse() -> None:
        results.update(run_rehearsal(Rehearsal(
            "paper-nominal", "mavlink", "realtime", "pd", str(out), plant_port, duration_s=10.0, countdown_s=1.0,
            quiet=True, autopilot_args=("--gcs", gcs) if flies is None else (), autopilot_command=flies)))

    flight = threading.Thread(target=rehearse)
    flight.start()
    mavproxy = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{relay.port}", "--target-system", "2",
         "--target-component", "1", "--nowait", "--default-modules=param", f"--state-basedir={tmp_path}"],
        cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in mavproxy.stdout], daemon=True).start()

    def wait_for(text: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.5)
            except queue.Empty:
                continue
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never said {text!r}")

    try:
        wait_for("Received 20 parameters")
        assert relay.asked_for >= LOST_INDICES  # the lost ones were asked for again, and answered
        mavproxy.stdin.write("param show PD_KP\n")
        mavproxy.stdin.flush()
        assert wait_for("PD_KP").split()[-1].startswith("5.84")
        mavproxy.stdin.write("param set PD_KP 6.5\n")
        mavproxy.stdin.flush()
        flight.join(120)
    finally:
        if mavproxy.poll() is None:
            mavproxy.stdin.close()
            mavproxy.terminate()
            mavproxy.wait(10)
        relay.close()
    assert results["exit_status"] == {"plant": 0, "autopilot": 0}, results
    run = read_recording(out)
    changes = [e for e in run.events if e["kind"] == "parameter_set"]
    assert [(e["name"], e["old"], e["new"]) for e in changes] == [("PD_KP", float32(PAPER_KP), 6.5)]
    change_seq = changes[0]["seq"]
    if build == "python":
        assert results["autopilot"]["parameter_sets"] == 1
    seqs, recorded, hand = hand_pd_commands(run, change_seq, 6.5)
    fs = 400.0
    assert (seqs >= change_seq).sum() > 100  # enough of the run after the change to tell
    assert np.max(np.abs(recorded - hand)) <= fs * 2.0 ** -23, np.max(np.abs(recorded - hand))
    # Against the gain it started with, the commands from the change on are far off.
    _, _, unchanged = hand_pd_commands(run, 10**9, 6.5)
    assert np.max(np.abs(recorded[seqs >= change_seq] - unchanged[seqs >= change_seq])) > 1e-3
    p = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(out), "--autopilot",
                        replays, "--port", str(free_udp_port()), "--json"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    doc = json.loads(p.stdout)
    assert p.returncode == 0 and doc["parameter_changes"] == 1, doc
    assert doc["max_difference_rad"] == {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}
