from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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
# pytest-xdist's workers inherit this process's environment after the default below: each
# starts from the value the suite was given instead.
_GIVEN = os.environ.setdefault("LAUNCH_HIL_JIT_GIVEN_TO_SUITE", os.environ.get(ENV_JIT, "unset"))
if _GIVEN == "unset":
    os.environ.pop(ENV_JIT, None)
else:
    os.environ[ENV_JIT] = _GIVEN
freeze_choice()
os.environ.setdefault(ENV_JIT, "0")


# Modules whose tests measure no time and fly no realtime loop (lockstep and offline only, ports
# their own): `make test` runs them first on every core (pytest -m parallel -n auto), then the
# rest one test at a time, since a realtime loop sharing this 2-core machine misses deadlines.
PARALLEL_MODULES = frozenset({
    "test_batch_equals_scalar", "test_campaign", "test_can", "test_command_timing", "test_controllers",
    "test_countdown", "test_kernels", "test_lock", "test_long_lived_autopilot", "test_mavlink", "test_pipe_records",
    "test_quaternion", "test_realism", "test_recording_reader", "test_scenarios_cli", "test_step_metrics",
    "test_streaming_stats", "test_vehicle", "test_wire_replay", "test_attitude_wrap",
    "test_flex", "test_filters", "test_margins_flex", "test_c_autopilot", "test_conformance", "test_parameters",
    "test_linear_model", "test_lockstep_polling",
})


@pytest.hookimpl(tryfirst=True)  # before -m selects by marker
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.stem in PARALLEL_MODULES:
            item.add_marker(pytest.mark.parallel)


@pytest.fixture(scope="session")
def c_autopilot() -> Path:
    """The C reference autopilot, built once (make test builds it first; a lock keeps parallel
    workers from building it twice at once)."""
    import fcntl

    repo = Path(__file__).resolve().parents[1]
    build = repo / "examples" / "c-autopilot"
    with open(build / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        p = subprocess.run(["make", "--no-print-directory", "-C", str(build), f"PYTHON={sys.executable}"],
                           capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    return build / "build" / "c-autopilot"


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
