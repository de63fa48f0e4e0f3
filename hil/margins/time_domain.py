"""The margins checked by flying: `hil margins --time-domain` raises the command delay (and, for
the PD, the gains) in the batch engine until the loop grows, and the runs around a margin
(here and in the rig, hil/margins/rig.py) fly the scenario clean, for long enough to judge."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from hil.margins.modes import binding_delay_margin_ms
from hil.offline.batch import simulate_batch
from plant_server.command_timing import CommandDelay
from plant_server.scenario import Scenario
from plant_server.sensors import SensorConfig
from rig_support.axes import ANGLE_OF, CHANNELS

TIME_DOMAIN_LANES = 8  # trials per round of the bracket (one batch lane each)
TIME_DOMAIN_ROUNDS = 3
# The sweeps' tops: three times the widest delay margin of the channels judged (so every
# channel's boundary lies inside); 6 dB past the largest gain margin.
DELAY_SWEEP_TOP, GAIN_SWEEP_ABOVE_DB = 3.0, 6.0
NO_MARGIN_DELAY_SWEEP_S, NO_MARGIN_GAIN_SWEEP = 0.05, 100.0  # where the analysis found none


EXCURSION_RAD = 2.0  # this far from the reference, a small-signal loop has already gone unstable


def _grows(angles: np.ndarray, channel: int, reference_rad: float) -> np.ndarray:
    """Per lane: the oscillation's envelope grows (the angle's step-to-step change over the
    last quarter of the run against the quarter before), the angle went more than
    EXCURSION_RAD from its reference (where a wrapped wire angle would bound it), or the lane
    left the model."""
    angle = angles[:, :, ANGLE_OF[channel]]
    with np.errstate(invalid="ignore"):
        away = np.nanmax(np.abs(angle - reference_rad), axis=0) > EXCURSION_RAD
    rate = np.abs(np.diff(angle, axis=0))
    n = len(rate)
    late, before = rate[3 * n // 4:].max(axis=0), rate[n // 2: 3 * n // 4].max(axis=0)
    floor = 1e-9 * np.nanmax(rate, axis=0)  # settled to rounding: not an oscillation
    return ~np.isfinite(late) | away | ((late > before) & (late > floor))


# A mode in a run without sensor noise grows when its RMS trends up at all (1/s). Not the rigid
# runs' -0.1 (hil/margins/rig.py): a phase-stabilised mode with little delay is stable but decays
# slowly (flexible-flight's first mode at 0.07 1/s with no command delay).
MODE_DECAYING_PER_S = 0.0


def clean(scenario: Scenario) -> Scenario:
    """The scenario as the boundary runs fly it (offline and in the rig): no disturbance, the
    sensors without noise or bias but with their delay (the margins count it: dropping it moved
    the boundary a period from the analysed one)."""
    delay = scenario.sensors.delay_periods if scenario.sensors.enabled else 0
    sensors = SensorConfig(enabled=True, delay_periods=delay) if delay else SensorConfig()
    return replace(scenario, sensors=sensors, disturbance=type(scenario.disturbance)())


RUN_CROSSOVER_PERIODS = 40  # periods of the slowest crossover a run flies, to see its envelope
MIN_RUN_S = 4.0
NO_CROSSOVER_RUN_S = 8.0
MIN_BENDING_RUN_S = 6.0  # a mode growing near its margin needs seconds to show


def run_duration_s(rows: list[dict[str, Any]]) -> float:
    """Long enough to see the envelope: RUN_CROSSOVER_PERIODS of the slowest crossover, at least MIN_RUN_S."""
    w = [r["pc_w_rad_s"] for r in rows if r.get("pc_w_rad_s")]
    return max(MIN_RUN_S, RUN_CROSSOVER_PERIODS * 2 * math.pi / min(w)) if w else NO_CROSSOVER_RUN_S


def boundary_run_s(scenario: Scenario, rows: list[dict[str, Any]]) -> float:
    """How long the runs around a margin fly (--time-domain, --rig): run_duration_s, and at least
    MIN_BENDING_RUN_S with bending modes."""
    return max(run_duration_s(rows), MIN_BENDING_RUN_S) if scenario.structure.bending else run_duration_s(rows)


def with_gain(config: AutopilotConfig, gain: float) -> AutopilotConfig:
    """The PD with both gains scaled (the time-domain gain sweep)."""
    g = config.pd_gains
    return replace(config, pd_gains=replace(g, kp=g.kp * gain, kd_s=g.kd_s * gain))


def time_domain(scenario: Scenario, config: AutopilotConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Fly the scenario offline (batch engine, one lane per trial) with the command delay
    raised, and (PD) the gains scaled with the swing limit lifted, until the envelope grows;
    the boundary is found by refining the bracket TIME_DOMAIN_ROUNDS times."""
    excited = [i for i, v in enumerate(scenario.command.as_tuple()) if v != 0.0]
    bent = list(scenario.structure.bent_channels)
    duration = boundary_run_s(scenario, rows)
    base = replace(clean(scenario), duration_s=duration)

    def unstable(scenarios: list[Scenario], configs: list[AutopilotConfig]) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging lane overflows, and is judged so
            run = simulate_batch(scenarios, configs, keep_trajectories=True)
        out = np.array([bool(m["failed"]) for m in run.metrics])
        if bent:
            # The structure judged by its own growth (the runs have no sensor noise): the rigid
            # envelope rule reads the servo dead band's limit cycle on these presets as growth.
            for ch in bent:
                out |= np.array([m[f"{ch}.bending_growth_per_s"] is not None
                                 and m[f"{ch}.bending_growth_per_s"] >= MODE_DECAYING_PER_S for m in run.metrics])
            return out
        for i in excited:
            out |= _grows(run.angles, i, scenario.command.as_tuple()[i])
        return out

    def boundary(lo: float, hi: float, trial: Any, log: bool = False) -> tuple[float | None, float | None]:
        """(largest stable, smallest unstable) values found in [lo, hi]."""
        for _ in range(TIME_DOMAIN_ROUNDS):
            grid = np.geomspace(lo, hi, TIME_DOMAIN_LANES) if log else np.linspace(lo, hi, TIME_DOMAIN_LANES)
            bad = trial(grid)
            if not bad.any():
                return float(grid[-1]), None
            first = int(np.argmax(bad))
            if first == 0:
                return None, float(grid[0])
            lo, hi = float(grid[first - 1]), float(grid[first])
        return lo, hi

    dms = [dm for r in rows if (dm := binding_delay_margin_ms(r)) is not None
           and CHANNELS.index(r["channel"]) in excited]
    top_s = DELAY_SWEEP_TOP * 1e-3 * max(dms) if dms else NO_MARGIN_DELAY_SWEEP_S
    stable_d, unstable_d = boundary(0.0, top_s, lambda grid: unstable(
        [replace(base, command_delay=CommandDelay(float(d))) for d in grid], [config] * len(grid)))
    out: dict[str, Any] = {"run_s": duration, "delay_stable_ms": None if stable_d is None else 1e3 * stable_d,
                           "delay_unstable_ms": None if unstable_d is None else 1e3 * unstable_d,
                           "channels_judged": bent or [CHANNELS[i] for i in excited],
                           "judged_by": "the bending's growth as sensed" if bent else "the attitude's envelope"}
    if config.controller == "pd":
        gms = [r["gm_db"] for r in rows if r["gm_db"] is not None and CHANNELS.index(r["channel"]) in excited]
        top = 10 ** ((max(gms) + GAIN_SWEEP_ABOVE_DB) / 20) if gms else NO_MARGIN_GAIN_SWEEP
        lifted = base.with_swing_limit(math.inf)  # the 1 kHz kick reaches the 400 rad stop at 1.12x gain
        stable_g, unstable_g = boundary(1.0, top, lambda grid: unstable(
            [lifted] * len(grid), [with_gain(config, float(g)) for g in grid]), log=True)
        out |= {"gain_stable_db": None if stable_g is None else 20 * math.log10(stable_g),
                "gain_unstable_db": None if unstable_g is None else 20 * math.log10(unstable_g),
                "gain_sweep_note": "swing limit lifted for the gain sweep"}
    return out
