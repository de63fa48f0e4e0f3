from __future__ import annotations

import os
import subprocess

import pytest

from hil.rig.processes import free_udp_port as _free_udp_port
from rig_support.jit import ENV_JIT, freeze_choice

# The suite starts a few hundred short-lived rig processes (plant servers, hil commands), and
# each would import numba and load the compiled kernels: about 0.8 s apiece, over four minutes
# of CI in all. Their checks are functional (lockstep is deterministic either way), and the
# compiled kernels are tested here, in this process (test_kernels, test_batch_equals_scalar,
# the in-memory lockstep), so the processes the suite starts run the kernels interpreted
# (docs/kernels.md: the same numbers). A test that needs them compiled says so in its
# subprocess's environment (the README tour runs what a reader runs).
freeze_choice()
os.environ.setdefault(ENV_JIT, "0")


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
