"""README's entrance cannot rot: every command of its five-minute tour, and the two processes
by hand, run here as written (from the checkout, as a reader types them)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text(encoding="utf-8")
# As a reader runs them: the kernels compiled (the suite's other processes run them interpreted).
AS_TYPED = {**os.environ, "LAUNCH_HIL_JIT": "1"}


def _block_after(heading: str, nth: int = 0) -> list[str]:
    section = README.split(heading, 1)[1]
    block = re.findall(r"```\n(.*?)```", section, flags=re.S)[nth]
    return [line.split("  #")[0].strip() for line in block.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


TOUR = _block_after("## A five-minute tour")


def test_the_tour_is_what_the_issue_promises():
    words = " ".join(TOUR)
    for needed in ("hil rehearse", "hil review", "--live", "hil campaign run", "--fault", "hil bench"):
        assert needed in words, needed
    assert len(README.splitlines()) <= 200


@pytest.mark.timeout(1200)
def test_every_tour_command_runs_as_written():
    # As on a fresh checkout: the campaign refuses a folder that holds one (README says so).
    shutil.rmtree(REPO / "out" / "tour-campaign", ignore_errors=True)
    for line in TOUR:
        started = time.monotonic()
        done = subprocess.run(shlex.split(line), cwd=REPO, capture_output=True, text=True, timeout=600, env=AS_TYPED)
        assert done.returncode == 0, f"{line}\n(exit {done.returncode})\n{done.stdout[-1500:]}\n{done.stderr[-1500:]}"
        print(f"{time.monotonic() - started:6.1f} s  {line}")


@pytest.mark.timeout(300)
def test_the_two_processes_by_hand():
    plant_line, autopilot_line = _block_after("The two processes by hand")
    plant = subprocess.Popen(shlex.split(plant_line), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True, env=AS_TYPED)
    try:
        # In either order: the autopilot heartbeats every second until a plant answers.
        autopilot = subprocess.run(shlex.split(autopilot_line), cwd=REPO, capture_output=True, text=True,
                                   timeout=240, env=AS_TYPED)
        assert autopilot.returncode == 0, autopilot.stderr[-1500:]
        plant.wait(timeout=60)
        assert plant.returncode == 0, plant.stderr.read()[-1500:] if plant.stderr else ""
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.wait(10)
