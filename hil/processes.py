"""Starting and stopping the rig's processes, with timeouts so nothing is left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Sequence


def python_module(module: str, args: Sequence[str]) -> list[str]:
    """argv running `module` with this interpreter (the venv's), whatever PATH says."""
    return [sys.executable, "-m", module, *args]


def start(argv: list[str], **kwargs: object) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(argv, env=env, **kwargs)  # type: ignore[call-overload]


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
