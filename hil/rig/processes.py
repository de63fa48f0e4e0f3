"""Starting and stopping the rig's processes, with timeouts so nothing is left behind."""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from protocols.mavlink_signing import KEY_ENV


def python_module(module: str, args: Sequence[str]) -> list[str]:
    """argv running `module` with this interpreter (the venv's), whatever PATH says."""
    return [sys.executable, "-m", module, *args]


def start(argv: list[str], extra_env: Mapping[str, str] | None = None, **kwargs: object) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    return subprocess.Popen(argv, env=env, **kwargs)  # type: ignore[call-overload]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing holds right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing holds right now (for a live view)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_signing_env(signing: bool) -> dict[str, str]:
    """A fresh MAVLink signing key for one run's two processes, through the environment
    (never the command line, which `ps` shows); empty when signing is off."""
    return {KEY_ENV: secrets.token_hex(32)} if signing else {}


def _wait_for(proc: subprocess.Popen, ready_file: Path, said: Callable[[Path], bool], timeout_s: float) -> bool:
    """Poll a plant-server's --ready-file until `said` holds; False if it exited or the timeout
    passed first."""
    deadline = time.monotonic() + timeout_s
    while not said(ready_file):
        if proc.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def wait_until_ready(proc: subprocess.Popen, ready_file: Path, timeout_s: float = 60.0) -> bool:
    """Wait for a plant-server started with --ready-file to say it listens; False if it
    exited or the timeout passed first."""
    return _wait_for(proc, ready_file, Path.exists, timeout_s)


def wait_until_connected(proc: subprocess.Popen, ready_file: Path, timeout_s: float = 60.0) -> bool:
    """Wait for a plant-server started with --ready-file to say the autopilot connected (so what
    is done next to either process is done to a closed loop, not to one still starting); False if
    it exited or the timeout passed first. (The plant replaces the file whole: once it exists, it
    stays.)"""
    return _wait_for(proc, ready_file, lambda f: f.exists() and "connected" in f.read_text(encoding="utf-8"),
                     timeout_s)


def stop(proc: subprocess.Popen, grace_s: float = 5.0) -> int:
    """SIGTERM, wait up to grace_s, then SIGKILL; returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
