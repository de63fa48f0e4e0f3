"""A real Ray cluster of two nodes, as `ray start` makes one, flying a campaign with --address.

The head listens on a free port of 127.0.0.2, a loopback address Ray does not rewrite (it
replaces 127.0.0.1 and localhost by the IP of the route outwards, off the loopback); a second
node joins it with its own CPU and a resource of its own. Both run `ray start --block` in a
process group of their own, so stopping them stops everything each started, whatever the test did.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from test_campaign import SMALL_SPEC

from hil.cli import main as hil_main
from rig_support.jit import ENV_JIT

pytest.importorskip("ray", reason="Ray is the [cluster] extra; make test installs it")
pytestmark = pytest.mark.timeout(300)

RAY = str(Path(sys.executable).with_name("ray"))
REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 120.0


HOST = "127.0.0.2"


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _wait_listening(port: int, head: subprocess.Popen, timeout_s: float) -> None:
    """Readiness of the head: its GCS accepts a connection (ray.init gives up on a head still starting)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and head.poll() is None:
        with socket.socket() as s:
            s.settimeout(1.0)
            if s.connect_ex((HOST, port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError(f"the Ray head did not listen on {HOST}:{port} within {timeout_s:g} s "
                         f"(exit status {head.poll()}): {Path(head.args[-1]).name}")


def _start(args: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([RAY, "start", "--block", "--disable-usage-stats", "--node-ip-address", HOST,
                             *args], stdout=log.open("wb"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=env, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM: `ray start --block` then stops the processes of its node; then the group, hard."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(30)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)


NODES_UP = """
import sys, time, ray
ray.init(address=sys.argv[1], log_to_driver=False, _node_ip_address=sys.argv[1].rsplit(":", 1)[0])
deadline = time.monotonic() + float(sys.argv[2])
while time.monotonic() < deadline:
    alive = [n for n in ray.nodes() if n["Alive"]]
    if len(alive) >= 2:
        print(len(alive)); sys.exit(0)
    time.sleep(0.5)
sys.exit(1)
"""


def test_a_two_node_cluster_flies_the_campaign_on_both_nodes_as_the_local_engine_does(tmp_path, capsys):
    (tmp_path / "small.toml").write_text('[coupling]\ninertia = true\nkinematic = true\n[command]\nyaw_rad = 0.3\n'
                                         '[run]\nduration_s = 0.6\n')
    spec = tmp_path / "small-spec.toml"
    spec.write_text(SMALL_SPEC)
    env = {**os.environ, ENV_JIT: "1"}  # the nodes' workers compiled, as the local engine here: bit for bit
    port = _free_tcp_port()
    address = f"{HOST}:{port}"
    # Ray's sockets live under its temp dir, and an AF_UNIX path is at most 107 bytes: a short one.
    ray_tmp = tempfile.mkdtemp(prefix="hil-ray-", dir="/tmp")
    head = _start(["--head", "--port", str(port), "--num-cpus", "1", "--resources", '{"hil_head": 1}',
                   "--include-dashboard", "false", "--temp-dir", ray_tmp], tmp_path / "head.log", env)
    nodes = [head]
    try:
        _wait_listening(port, head, START_TIMEOUT_S)
        nodes.append(_start(["--address", address, "--num-cpus", "1", "--resources", '{"hil_second": 1}'],
                            tmp_path / "second.log", env))
        up = subprocess.run([sys.executable, "-c", NODES_UP, address, str(START_TIMEOUT_S)], env=env,
                            capture_output=True, text=True, timeout=START_TIMEOUT_S + 60)
        assert up.returncode == 0, (up.stderr[-2000:], (tmp_path / "head.log").read_text()[-2000:],
                                    (tmp_path / "second.log").read_text()[-2000:])
        remote = tmp_path / "cluster"
        flown = subprocess.run([sys.executable, "-m", "hil.cli", "campaign", "run", str(spec), "--out", str(remote),
                                "--engine", "ray", "--address", address, "--json"], cwd=REPO, env=env,
                               capture_output=True, text=True, timeout=240)
        assert flown.returncode == 0, flown.stderr[-3000:]
        summary = json.loads(flown.stdout)
    finally:
        for proc in reversed(nodes):
            _stop(proc)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert len(summary["ray_nodes"]) == 2, summary["ray_nodes"]  # both nodes flew units
    assert sum(summary["ray_nodes"].values()) == 5  # 40 cases in batches of 8, both controllers a unit
    local = tmp_path / "local"
    assert hil_main(["campaign", "run", str(spec), "--out", str(local), "--json"]) == 0
    capsys.readouterr()
    import pyarrow.parquet as pq

    assert pq.read_table(remote / "cases.parquet").equals(pq.read_table(local / "cases.parquet"))
    assert all(p.poll() is not None for p in nodes)
