"""`hil bench campaign`: the same cases through the scalar loop and the batch engine, and a
campaign with both controllers on the local engine (and, with --engine ray, on Ray beside it).
Figures, never asserts.

Targets on this 2-core machine, paper-coupled with the fuzzy controller, 3 s at 1 kHz: the
batch engine (compiled lanes, one thread) at least 40x the scalar interpreted loop per core
(stretch 80x); 100,000 cases x 2 controllers within 120 s wall on the local engine (stretch
60 s). The scalar loop is measured twice: interpreted throughout (a fresh process with
LAUNCH_HIL_JIT=0, what a machine without numba runs) and as the rig runs it (the plant's
period compiled, the controllers interpreted as in the autopilot).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from autopilot.attitude import AutopilotConfig
from hil.offline.batch import simulate_batch
from hil.offline.simulate import simulate
from plant_server.scenario import load_scenario
from rig_support.jit import ENV_JIT

TARGET_RATIO, STRETCH_RATIO = 40.0, 80.0
TARGET_CAMPAIGN_S, STRETCH_CAMPAIGN_S, TARGET_RUNS = 120.0, 60.0, 100_000
ROOT = Path(__file__).resolve().parents[2]

_INTERPRETED = """
import sys, time
from autopilot.attitude import AutopilotConfig
from hil.offline.simulate import simulate
from plant_server.scenario import load_scenario
s, c, n = load_scenario("paper-coupled"), AutopilotConfig("fuzzy"), int(sys.argv[1])
simulate(s, c)
t0 = time.perf_counter()
for _ in range(n):
    simulate(s, c)
print(n / (time.perf_counter() - t0))
"""


def _interpreted_cases_per_s(n: int) -> float:
    run = subprocess.run([sys.executable, "-c", _INTERPRETED, str(n)], cwd=ROOT, env={**os.environ, ENV_JIT: "0"},
                         capture_output=True, text=True, timeout=600)
    if run.returncode:
        raise RuntimeError(f"the interpreted scalar loop failed: {run.stderr.strip()[-400:]}")
    return float(run.stdout)


def _verdict(value: float, target: float, stretch: float, larger_is_better: bool = True) -> str:
    met = value >= target if larger_is_better else value <= target
    if not met:
        return f"MISSED by {target / value:.2f}x" if larger_is_better else f"MISSED by {value - target:.0f} s"
    best = value >= stretch if larger_is_better else value <= stretch
    return "met, stretch met too" if best else "met"


def run_campaign_benchmark(batch: int = 2048, scalar_cases: int = 10, campaign_runs: int = 10_000,
                           workers: int | None = None, engines: tuple[str, ...] = ("local",)) -> str:
    base = load_scenario("paper-coupled")
    cases = [replace(base, command=replace(base.command, yaw_rad=-0.75 + 1.5 * i / batch)) for i in range(batch)]
    config = AutopilotConfig("fuzzy")
    interpreted = _interpreted_cases_per_s(scalar_cases)
    simulate(cases[0], config)  # compile or load the plant's period first
    t0 = time.perf_counter()
    for s in cases[:scalar_cases]:
        simulate(s, config)
    scalar = scalar_cases / (time.perf_counter() - t0)
    simulate_batch(cases[:2], [config] * 2)  # and the lane loop
    t0 = time.perf_counter()
    simulate_batch(cases, [config] * batch)
    batched = batch / (time.perf_counter() - t0)
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ratio = batched / interpreted
    lines = ["paper-coupled, fuzzy, 3 s at 1 kHz, one process (one core):",
             f"  scalar loop, interpreted      {interpreted:8.1f} cases/s",
             f"  scalar loop, as the rig runs  {scalar:8.1f} cases/s  (the plant's period compiled)",
             f"  batch engine, compiled lanes  {batched:8.1f} cases/s  ({batch} lanes a batch; peak memory "
             f"{rss_mib:.0f} MiB)",
             f"  ratio {ratio:.1f}x the interpreted loop per core (target >= {TARGET_RATIO:g}x, stretch "
             f"{STRETCH_RATIO:g}x: {_verdict(ratio, TARGET_RATIO, STRETCH_RATIO)}); {batched / scalar:.1f}x the rig's"]
    if campaign_runs:
        from hil.campaign.engine import collect, execute, plan, write_manifest
        from hil.campaign.spec import load_spec

        # `make campaign` scaled: the shipped file as it is (its batch size too), more runs.
        spec = load_spec(ROOT / "campaigns" / "coupled-dispersions.toml", campaign_runs)
        scale = campaign_runs / TARGET_RUNS
        target, stretch = TARGET_CAMPAIGN_S * scale, STRETCH_CAMPAIGN_S * scale
        n = campaign_runs * len(spec.controllers)
        for engine in engines:
            with tempfile.TemporaryDirectory(prefix="hil-bench-campaign-") as tmp:
                out = Path(tmp)
                t0 = time.perf_counter()
                batches = plan(spec)
                write_manifest(out, spec, batches, engine)
                execute(spec, batches, out, engine, workers)
                collect(out, spec, batches)
                wall = time.perf_counter() - t0
            lines.append(
                f"campaign coupled-dispersions, {campaign_runs} cases x {len(spec.controllers)} controllers "
                f"({spec.batch_size} cases a batch), {engine} "
                f"engine: {wall:.1f} s wall ({n / wall:.0f} cases/s; target {target:g} s, stretch {stretch:g} s"
                + (f" (scaled from {TARGET_RUNS} cases)" if campaign_runs != TARGET_RUNS else "")
                + f": {_verdict(wall, target, stretch, larger_is_better=False)})")
    return "\n".join(lines)

