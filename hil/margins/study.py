"""`hil margins`: what one controller's study holds, decided here so the command line only parses
and prints: the margins at every schedule point; for the fuzzy PD its axis slopes, its amplitude
study and, where the small-signal loop is unstable, the limit cycle it grows into (predicted and
flown); and, when asked, the time-domain boundary, the rig around the margin that binds and the
loop measured in the rig."""

from __future__ import annotations

from typing import Any

from autopilot.attitude import AutopilotConfig
from hil.margins import report
from hil.margins.analysis import analyse
from hil.margins.controller_response import fuzzy_axis_slopes
from hil.margins.measure import measure as measure_loop
from hil.margins.nonlinear import limit_cycle, simulated_oscillation
from hil.margins.rig import rig_study
from hil.margins.time_domain import time_domain
from plant_server.scenario import Scenario


def study(scenario: Scenario, config: AutopilotConfig, *, with_time_domain: bool = False, rig: bool = False,
          measure: bool = False, out_dir: str | None = None, config_path: str | None = None) -> dict[str, Any]:
    """One controller's entry of `hil margins --json` (MarginsError where it cannot be analysed)."""
    rows = analyse(scenario, config)
    entry: dict[str, Any] = {"rows": rows}
    if config.controller == "fuzzy":
        entry["axis_slopes"] = dict(zip(("de_rad_per_rad", "dde_rad_per_rad_s"), fuzzy_axis_slopes(config)))
        entry["amplitudes"] = report.amplitude_study(scenario, config)
        if not all(r["stable"] for r in rows):  # where the small signal grows, what does it grow to?
            entry["limit_cycle"] = {"predicted": limit_cycle(scenario, config),
                                    "simulated": simulated_oscillation(scenario, config)}
    if with_time_domain:
        entry["time_domain"] = time_domain(scenario, config, rows)
    if rig:
        found = rig_study(scenario, config, rows, out_dir, config_path)
        if found is not None:
            entry["rig"] = found
    if measure:
        entry["measured"] = measure_loop(scenario, config.controller, out_dir, config, config_path)
    return entry
