"""Starting and stopping the rig's processes, with timeouts so nothing is left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def python_module(module: str, args: Sequence[str]) -> list[str]:
    """argv running `module` with this interpreter (the venv's), whatever PATH says."""
    return [sys.executable, "-m", module, *args]


def start(argv: list[str], **kwargs: object) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(argv, env=env, **kwargs)  # type: ignore[call-overload]


def wait_until_ready(proc: subprocess.Popen, ready_file: Path, timeout_s: float = 60.0) -> bool:
    """Wait for a plant-server started with --ready-file to say it listens; False if it
    exited or the timeout passed first."""
    deadline = time.monotonic() + timeout_s
    while not ready_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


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
