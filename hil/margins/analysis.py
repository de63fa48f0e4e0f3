"""Stability margins of each channel's loop, the way launch-vehicle GNC qualifies an autopilot.

Frozen time: the vehicle is linearised at the commanded attitude with zero body rates (the
inertia coupling's rate products vanish there; the kinematic coupling leaves the Euler-rate
matrix of the commanded roll and yaw; the earth-rate terms, of order 1e-4 1/s, are left out),
with the coefficients of one schedule point. Discrete time at the scenario's rate: the servo
(first or second order) is integrated with the vehicle under a zero-order hold; the modelled
command delay enters exactly (its whole periods as z^-n, its fraction by the modified hold);
the actuator's and the sensors' delays are whole periods. The controller is as implemented:
the PD's backward-difference derivative and its backward-Euler filter; the fuzzy PD by its
small-signal gain, the limit of its describing function as the amplitude goes to zero (with
the axis-slope linearisation beside it), or at a given amplitude. Each channel's loop is broken
at its swing command with the other two closed (launch-vehicle practice). Left out of the
small-signal loop, and said so in every report: the servo's rate limit, dead band and
position stop (no small-signal gain), an integrated attitude (taken as measured), disturbances.

python-control does the linear algebra (`stability_margins` on the loop's frequency response; the
disk margin follows from the same response, and the tests check it against python-control's
`disk_margins` on a transfer function). It is the `[analysis]` extra.

The parts, one job each: the linear plant (hil/margins/linear_plant.py), the controllers'
responses (controller_response.py), the broken loops, their margins and the closed loop's poles
(loop.py), the structural modes' verdicts (modes.py), the time-domain check (time_domain.py), the
limit cycle beyond small signal (nonlinear.py), the timing budget (budget.py), the error and the
extra's loaders (extra.py). This module runs the study over the schedule's points (`analyse`, and
`case_margins` per campaign case); study.py assembles what `hil margins` prints per controller.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from hil.margins.controller_response import (
    COARSE_DF_FREQUENCIES,
    DF_POINTS,
    SMALL_AMPLITUDE,
    controller_response,
    derivative_response,
    describing_function,
    filtered_controllers,
    fuzzy_axis_slopes,
    loop_controllers,
    pd_response,
)
from hil.margins.extra import (
    EXTRA_HINT,
    MarginsError,
    python_control,
    scipy_module,
)
from hil.margins.linear_plant import (
    coefficients,
    continuous_plant,
    discrete_plant,
    plant_delay_periods,
    plant_response,
    schedule_points,
    with_structure,
)
from hil.margins.loop import (
    MODE_POINTS,
    N_FREQUENCIES,
    Margins,
    analysis_grid,
    broken_loop,
    closed_loop_poles,
    closed_loop_spectral_radius,
    disk_margin,
    frequency_grid,
    margins_of,
    structure_grid,
)
from hil.margins.modes import binding_delay_margin_ms, mode_margins, rigid_body, structure_modes
from hil.margins.nonlinear import (
    DUAL_POINTS,
    dual_input_df,
    limit_cycle,
    simulated_oscillation,
)
from hil.margins.time_domain import (
    EXCURSION_RAD,
    MODE_DECAYING_PER_S,
    TIME_DOMAIN_LANES,
    TIME_DOMAIN_ROUNDS,
    boundary_run_s,
    clean,
    run_duration_s,
    time_domain,
    with_gain,
)
from plant_server.scenario import Scenario
from rig_support.axes import CHANNELS

# The study's entry points (below) and, for callers that want one namespace (hil.margins.report,
# the tests), its parts' public names.
__all__ = [
    "CAMPAIGN_FREQUENCIES",
    "CHANNELS",
    "COARSE_DF_FREQUENCIES",
    "DF_POINTS",
    "DUAL_POINTS",
    "EXCURSION_RAD",
    "EXTRA_HINT",
    "LEFT_OUT",
    "MODE_DECAYING_PER_S",
    "MODE_POINTS",
    "N_FREQUENCIES",
    "SMALL_AMPLITUDE",
    "TIME_DOMAIN_LANES",
    "TIME_DOMAIN_ROUNDS",
    "Margins",
    "MarginsError",
    "analyse",
    "boundary_run_s",
    "broken_loop",
    "case_margins",
    "check_analysable",
    "clean",
    "closed_loop_poles",
    "closed_loop_spectral_radius",
    "coefficients",
    "continuous_plant",
    "controller_response",
    "derivative_response",
    "describing_function",
    "discrete_plant",
    "disk_margin",
    "dual_input_df",
    "filtered_controllers",
    "frequency_grid",
    "fuzzy_axis_slopes",
    "limit_cycle",
    "loop_for_plot",
    "margins_of",
    "pd_response",
    "plant_delay_periods",
    "plant_response",
    "python_control",
    "run_duration_s",
    "schedule_points",
    "scipy_module",
    "simulated_oscillation",
    "structure_grid",
    "time_domain",
    "with_gain",
    "with_structure",
]

MIN_RATE_HZ = 10.0  # a period well inside the model's ~6 rad/s dynamics
LEFT_OUT = ("servo rate limit, dead band and position stop (no small-signal gain)",
            "an integrated attitude (taken as measured)", "disturbances and sensor noise",
            "earth-rate terms (of order 1e-4 1/s)")


def check_analysable(scenario: Scenario) -> None:
    if all(v == 0.0 for v in scenario.command.as_tuple()):
        raise MarginsError(f"{scenario.source}: no step commanded: nothing to linearise about")
    if scenario.rate_hz < MIN_RATE_HZ:
        raise MarginsError(f"{scenario.source}: {scenario.rate_hz:g} Hz is too low a rate for the model's "
                           f"dynamics (about 6 rad/s): at least {MIN_RATE_HZ:g} Hz")


def analyse(scenario: Scenario, config: AutopilotConfig, command_delay_s: float | None = None,
            amplitude_rad: float | None = None, n_frequencies: int = N_FREQUENCIES,
            with_radius: bool = True) -> list[dict[str, Any]]:
    """One row per (schedule point, channel): margins of the broken loop, with the fuzzy
    PD's axis-slope linearisation beside its describing-function limit."""
    check_analysable(scenario)
    period = 1.0 / scenario.rate_hz
    w = analysis_grid(scenario, n_frequencies)
    c = loop_controllers(config, w, scenario.rate_hz, amplitude_rad=amplitude_rad)
    c_slopes = loop_controllers(config, w, scenario.rate_hz, "slopes") if config.controller == "fuzzy" else None
    rigid_scenario = rigid_body(scenario)
    rows = []
    for label, t in schedule_points(scenario):
        modes = structure_modes(scenario, t)
        p = plant_response(rigid_scenario, w, t, command_delay_s)
        p_flex = plant_response(scenario, w, t, command_delay_s) if modes else p
        poles = closed_loop_poles(scenario, config, t, command_delay_s=command_delay_s) if with_radius else None
        rigid_poles = closed_loop_poles(rigid_scenario, config, t, command_delay_s=command_delay_s) \
            if with_radius and modes else None
        radius = None if poles is None else float(np.max(np.abs(poles)))
        for i, ch in enumerate(CHANNELS):
            row: dict[str, Any] = {"point": label, "time_s": t, "channel": ch, "controller": config.controller,
                                   **margins_of(broken_loop(p, c, i), w).as_dict(),
                                   "closed_loop_radius": radius, "stable": None if radius is None else radius < 1.0}
            if c_slopes is not None:
                row["slopes"] = margins_of(broken_loop(p, c_slopes, i), w).as_dict()
            if modes:
                loop = broken_loop(p_flex, c, i)
                row["modes"] = [{**mode, **mode_margins(loop, w, mode["frequency_rad_s"], poles, period, rigid_poles)}
                                for mode in modes if mode["channel"] == ch]
            rows.append(row)
    return rows


def loop_for_plot(scenario: Scenario, config: AutopilotConfig, channel: int,
                  time_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    w = analysis_grid(scenario)
    return w, broken_loop(plant_response(scenario, w, time_s), loop_controllers(config, w, scenario.rate_hz), channel)


CAMPAIGN_FREQUENCIES = 600


def case_margins(scenario: Scenario, config: AutopilotConfig) -> dict[str, float | None]:
    """`<channel>.gm_db`, `.pm_deg`, `.dm_ms` of one dispersed case: the tightest schedule point
    of each (None where the small-signal loop has no such margin), on a coarser grid. With a
    structure, `dm_ms` is the margin that binds (a phase-stabilised mode's where it is tighter;
    None with an unstable mode), the modes judged by the closed loop's poles."""
    try:
        check_analysable(scenario)
        rows = analyse(scenario, config, n_frequencies=CAMPAIGN_FREQUENCIES, with_radius=scenario.structure.active)
    except (MarginsError, np.linalg.LinAlgError, ValueError):
        return {f"{ch}.{k}": None for ch in CHANNELS for k in ("gm_db", "pm_deg", "dm_ms")}
    out: dict[str, float | None] = {}
    for ch in CHANNELS:
        for key in ("gm_db", "pm_deg", "dm_ms"):
            values = [binding_delay_margin_ms(r) if key == "dm_ms" else r[key] for r in rows if r["channel"] == ch]
            out[f"{ch}.{key}"] = None if any(v is None for v in values) else min(values)
    return out
