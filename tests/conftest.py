from __future__ import annotations

import subprocess

import pytest

from hil.rig.processes import free_udp_port as _free_udp_port


@pytest.fixture
def free_udp_port() -> int:
    return _free_udp_port()


@pytest.fixture
def procs():
    """Processes a test starts; any still running at its end are killed and reaped."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
            p.wait(10)
