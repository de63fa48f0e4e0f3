"""`hil bench campaign`: the same cases through the scalar loop and the batch engine, and a
10,000-case campaign with both controllers on the local engine. Figures, never asserts.

Targets on this 2-core machine, paper-coupled with the fuzzy controller, 3 s at 1 kHz: the
batch engine at least 20x the scalar loop per core (stretch 50x); 10,000 cases x 2
controllers under 60 s wall with the local engine.
"""

from __future__ import annotations

import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from autopilot.attitude import AutopilotConfig
from hil.offline.batch import simulate_batch
from hil.offline.simulate import simulate
from plant_server.scenario import load_scenario

TARGET_RATIO, STRETCH_RATIO, TARGET_CAMPAIGN_S = 20.0, 50.0, 60.0


def run_campaign_benchmark(batch: int = 2048, scalar_cases: int = 20, campaign_runs: int = 10_000,
                           workers: int | None = None) -> str:
    base = load_scenario("paper-coupled")
    cases = [replace(base, command=replace(base.command, yaw_rad=-0.75 + 1.5 * i / batch)) for i in range(batch)]
    config = AutopilotConfig("fuzzy")
    t0 = time.perf_counter()
    for s in cases[:scalar_cases]:
        simulate(s, config)
    scalar = scalar_cases / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    simulate_batch(cases, [config] * batch)
    batched = batch / (time.perf_counter() - t0)
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ratio = batched / scalar
    lines = ["paper-coupled, fuzzy, 3 s at 1 kHz, one process (one core):",
             f"  scalar loop   {scalar:8.1f} cases/s",
             f"  batch engine  {batched:8.1f} cases/s  ({batch} lanes a batch; peak memory {rss_mib:.0f} MiB)",
             f"  ratio         {ratio:8.1f}x per core (target >= {TARGET_RATIO:g}x, stretch {STRETCH_RATIO:g}x)"
             + ("" if ratio >= TARGET_RATIO else f": MISSED by {TARGET_RATIO / ratio:.2f}x")]
    if campaign_runs:
        from hil.campaign.engine import collect, execute, plan, write_manifest
        from hil.campaign.spec import load_spec

        spec = replace(load_spec(Path(__file__).resolve().parents[1] / "campaigns" / "coupled-dispersions.toml",
                                 campaign_runs), batch_size=batch)
        with tempfile.TemporaryDirectory(prefix="hil-bench-campaign-") as tmp:
            out = Path(tmp)
            t0 = time.perf_counter()
            batches = plan(spec)
            write_manifest(out, spec, batches, "local")
            execute(spec, batches, out, "local", workers)
            collect(out, spec, batches)
            wall = time.perf_counter() - t0
        n = campaign_runs * len(spec.controllers)
        lines += [f"campaign coupled-dispersions, {campaign_runs} cases x {len(spec.controllers)} controllers, "
                  f"local engine: {wall:.1f} s wall ({n / wall:.0f} cases/s; target < {TARGET_CAMPAIGN_S:g} s"
                  + (")" if wall < TARGET_CAMPAIGN_S else f": MISSED by {wall - TARGET_CAMPAIGN_S:.0f} s)")]
    return "\n".join(lines)
