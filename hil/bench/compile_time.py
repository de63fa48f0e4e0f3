"""What compiling the kernels costs: first run (empty cache) and cached start-up, each in a
fresh process, for the plant (its period kernel, loaded before the plant server starts) and
the batch engine (the lane loop). Printed by `hil bench sim`; figures, never asserts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from rig_support.jit import ENV_CACHE, ENV_JIT

# In the child: seconds to a plant ready to fly, then to a first one-lane batch.
_CHILD = """
import json, sys, time
t0 = time.perf_counter()
from plant_server.scenario import load_scenario
from autopilot.attitude import AutopilotConfig
s = load_scenario("paper-coupled")
s.plant()
t1 = time.perf_counter()
from hil.offline.batch import simulate_batch
simulate_batch([s], [AutopilotConfig("fuzzy")])
t2 = time.perf_counter()
json.dump({"plant_s": t1 - t0, "lanes_s": t2 - t1}, sys.stdout)
"""
ROOT = Path(__file__).resolve().parents[2]


def _child(env: dict[str, str]) -> dict[str, float]:
    run = subprocess.run([sys.executable, "-c", _CHILD], cwd=ROOT, env={**os.environ, **env}, capture_output=True,
                         text=True, timeout=600)
    if run.returncode:
        raise RuntimeError(f"compile benchmark child failed: {run.stderr.strip()[-400:]}")
    return json.loads(run.stdout)


def run_compile_benchmark() -> str:
    with tempfile.TemporaryDirectory(prefix="hil-bench-numba-") as cache:
        cold = _child({ENV_CACHE: cache})
        warm = _child({ENV_CACHE: cache})
    plain = _child({ENV_JIT: "0"})
    cost = warm["plant_s"] - plain["plant_s"]
    return "\n".join([
        "compiling the kernels (fresh processes; paper-coupled, fuzzy):",
        f"  first run, empty cache:  plant ready in {cold['plant_s']:.1f} s, lane loop in {cold['lanes_s']:.1f} s more",
        f"  cached start-up:         plant ready in {warm['plant_s']:.2f} s, lane loop in {warm['lanes_s']:.2f} s more",
        f"  interpreted (no numba):  plant ready in {plain['plant_s']:.2f} s",
        f"  the compiled plant's start-up cost on a warm cache: {cost:+.2f} s (target <= 2 s"
        + (")" if cost <= 2.0 else f": MISSED by {cost - 2.0:.2f} s)"),
    ])
