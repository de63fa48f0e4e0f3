"""Benchmark: how much faster than real time the offline closed loop runs, two ways.

The object loop (hil/offline/simulate.py: Plant and controller objects, as lockstep drives
them; the plant's period compiled, the controllers interpreted as the autopilot runs them)
and the whole loop compiled (one lane of the batch engine, hil/offline/lanes.py)."""

from __future__ import annotations

import cProfile
import io
import pstats
import time
from dataclasses import replace

from autopilot.attitude import AutopilotConfig
from hil.offline.batch import simulate_batch
from hil.offline.simulate import simulate
from plant_server.command_timing import CommandDelay
from plant_server.scenario import Scenario, load_scenario

TARGET_REALTIME_FACTOR = 100.0  # the object loop
TARGET_COMPILED_FACTOR = 300.0  # the whole loop compiled
# The target is the paper's model; the realism path (servo states integrated with the
# vehicle, staged coefficients, sensors) is printed beside it for what it costs.
TARGETED = "paper-coupled"


def run_sim_benchmarks(scenarios: list[str], controller: str, sim_seconds: float, profile: bool = False,
                       compile_times: bool = True) -> str:
    parts = [run_sim_benchmark(s, controller, sim_seconds, profile) for s in scenarios]
    if compile_times:
        from hil.bench.compile_time import run_compile_benchmark

        parts.append(run_compile_benchmark())
    return "\n\n".join(parts)


def _best_compiled_s(scenario: Scenario, config: AutopilotConfig) -> float:
    simulate_batch([replace(scenario, duration_s=0.1)], [config])  # warm-up (and compile)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        simulate_batch([scenario], [config])
        best = min(best, time.perf_counter() - start)
    return best


def _best_s(scenario: Scenario, config: AutopilotConfig) -> float:
    simulate(replace(scenario, duration_s=0.1), config)  # warm-up
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        simulate(scenario, config)
        best = min(best, time.perf_counter() - start)
    return best


def run_sim_benchmark(scenario_name: str, controller: str, sim_seconds: float, profile: bool = False) -> str:
    scenario = replace(load_scenario(scenario_name), duration_s=sim_seconds)
    config = AutopilotConfig(controller)
    best = _best_s(scenario, config)
    factor = sim_seconds / best
    # Every period split by a command landing inside it (a modelled 0.4 ms delay): what the
    # realtime plant pays in a period whose answer arrives after its start.
    split = _best_s(replace(scenario, command_delay=CommandDelay(0.4e-3)), config)
    targeted = scenario.name == TARGETED
    whole = _best_compiled_s(scenario, config)
    whole_factor = sim_seconds / whole
    lines = [
        f"offline loop: {scenario.name}, {controller}, {scenario.rate_hz:g} Hz x {scenario.physics_substeps} "
        f"RK4 substep(s), {sim_seconds:g} simulated s",
        f"best of 3: {best:.3f} s wall -> {factor:.0f}x real time ({1e6 * best / scenario.steps:.1f} us per control "
        "period; " + (f"target >= {TARGET_REALTIME_FACTOR:.0f}x)" if targeted else "no target: the realism path)"),
        f"every period split by a command arriving 0.4 ms into it: {1e6 * split / scenario.steps:.1f} us per period "
        f"(+{1e6 * (split - best) / scenario.steps:.1f} us for the second piece)",
        f"the whole loop compiled (one batch lane): {whole:.3f} s -> {whole_factor:.0f}x real time "
        f"({1e6 * whole / scenario.steps:.2f} us per period, metrics included; "
        + (f"target >= {TARGET_COMPILED_FACTOR:.0f}x" + ("" if whole_factor >= TARGET_COMPILED_FACTOR else
                                                         f": MISSED by {TARGET_COMPILED_FACTOR / whole_factor:.2f}x")
           if targeted else "no target") + ")",
    ]
    if profile or (targeted and factor < TARGET_REALTIME_FACTOR):
        prof = cProfile.Profile()
        prof.enable()
        simulate(scenario, config)
        prof.disable()
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(8)
        lines.append("where the time goes (cProfile, tottime):")
        lines.append(buf.getvalue())
    return "\n".join(lines)
