"""docs/can.md's route for a machine without SocketCAN, run as written: tools/vcan-vm around
`hil rehearse --transport can --can-channel vcan0 --mode lockstep --duration-s 1.2`, from the host.

Where this kernel has vcan0 the route is not needed (the vcan tests run natively); without qemu
(and without root to install it) it cannot run, and says so.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from logs.loop_metrics import loop_results
from logs.recording import read_recording
from protocols.can_link import vcan0_available

REPO = Path(__file__).resolve().parents[1]
COMMAND = [".venv/bin/hil", "rehearse", "--transport", "can", "--can-channel", "vcan0", "--mode", "lockstep",
           "--duration-s", "1.2"]
OUT = REPO / "out" / "paper-nominal-pd-can-lockstep.mcap"


@pytest.mark.timeout(900)
def test_the_documented_vm_route_rehearses_over_vcan0():
    if vcan0_available():
        pytest.skip("vcan0 is here: the route through the VM is for kernels without it")
    if shutil.which("qemu-system-x86_64") is None and os.geteuid() != 0:
        pytest.skip("no qemu, and not root to install it: tools/vcan-vm cannot run here")
    env = {k: v for k, v in os.environ.items() if k != "LAUNCH_HIL_JIT"}  # as a user types it
    OUT.unlink(missing_ok=True)
    done = subprocess.run(["tools/vcan-vm", *COMMAND], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=840)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    run = read_recording(OUT)
    assert run.complete and run.run.get("transport") == "can"
    # The whole run, every state answered over a real SocketCAN bus (lockstep: nothing is lost).
    result = loop_results(run)
    assert result["states_sent"] == result["states_answered"] > 1000, result
