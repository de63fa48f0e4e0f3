"""The timing budget every rehearsal and review reports: the loop's measured actuation delay as
a share of each channel's delay margin (hil/margins), flagged above a budget share of it.

A delay margin says how much more delay the loop takes before it goes unstable; the budget keeps
the rig's own delay a small share of it. DEFAULT_BUDGET, the share flagged unless `--latency-budget`
says otherwise, is this rig's choice: the loop's delay an order of magnitude below the margin.
Without the [analysis] extra (python-control, scipy) the budget says it is unavailable and why.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from autopilot.attitude import AutopilotConfig
from hil.margins.extra import MarginsError
from hil.margins.modes import binding, binding_delay_margin_ms
from logs.tables import format_table
from plant_server.command_timing import CommandDelay
from plant_server.scenario import Scenario
from rig_support.axes import CHANNELS

DEFAULT_BUDGET = 0.10


def timing_budget(scenario: Scenario, config: AutopilotConfig, delay_us: dict[str, float | None],
                  budget: float = DEFAULT_BUDGET, flown_s: float | None = None) -> dict[str, Any]:
    """The loop's measured actuation delay (p50, p99, max) as a share of each channel's delay
    margin at the tightest schedule point of the flown time (margins without a modelled delay:
    the measured delay is the loop's own). Flags p99 above `budget` of the margin, or max above it."""
    # The campaign's coarser grid and no eigenvalues: the budget needs the delay margins only,
    # and runs after every rehearsal (under the VM's emulated CPU too).
    # With a structure the poles say which modes are unstable (a 0 dB crossing's phase cannot).
    # Here, not at import: the command line imports this module for DEFAULT_BUDGET, and every
    # `hil` command would otherwise load the whole analysis (0.14 s measured) to print its help.
    from hil.margins.analysis import CAMPAIGN_FREQUENCIES, analyse
    from hil.margins.linear_plant import schedule_points

    rows = analyse(replace_delay(scenario), config, n_frequencies=CAMPAIGN_FREQUENCIES,
                   with_radius=scenario.structure.active)
    points = schedule_points(scenario)
    if flown_s is not None and scenario.schedule is not None:
        inside = [t for _, t in points if t <= flown_s + 1e-9] or [points[0][1]]
        rows = [r for r in rows if r["time_s"] in inside]
    out: dict[str, Any] = {"budget": budget, "channels": {}, "flags": []}
    for ch in CHANNELS:
        ch_rows = [r for r in rows if r["channel"] == ch]
        # The margin that binds: the rigid loop's or a phase-stabilised mode's (hil/margins/modes.py).
        finite = [(dm, r) for r in ch_rows if (dm := binding_delay_margin_ms(r)) is not None]
        unstable_mode = any(md["status"] == "UNSTABLE" for r in ch_rows for md in r.get("modes", []))
        if not finite or unstable_mode:
            what = "a structural mode is unstable" if unstable_mode else "the small-signal loop is unstable"
            out["channels"][ch] = {"dm_ms": None, "point": None, "note": f"no delay margin: {what}"}
            out["flags"].append(f"{ch}: no delay margin ({what})")
            continue
        dm_ms, tight = min(finite, key=lambda f: f[0])
        dm_us = dm_ms * 1e3
        shares = {k: (None if v is None else v / dm_us) for k, v in delay_us.items()}
        out["channels"][ch] = {"dm_ms": dm_ms, "point": tight["point"], "binds": binding(tight)[1], "share": shares}
        if shares.get("p99_us") is not None and shares["p99_us"] > budget:
            out["flags"].append(f"{ch}: actuation delay p99 is {100 * shares['p99_us']:.1f} % of the delay margin "
                                f"(budget {100 * budget:g} %)")
        if shares.get("max_us") is not None and shares["max_us"] > 1.0:
            out["flags"].append(f"{ch}: actuation delay max exceeds the delay margin ({delay_us['max_us']:.0f} us "
                                f"against {dm_us:.0f} us)")
    return out


def replace_delay(scenario: Scenario) -> Scenario:
    """The scenario without a modelled command delay: the measured delay is the loop's own."""
    return replace(scenario, command_delay=CommandDelay())


def format_budget(b: dict[str, Any]) -> str:
    rows = []
    for ch, c in b["channels"].items():
        if c["dm_ms"] is None:
            rows.append([ch, "-", c.get("note", "-"), "-", "-", "-", "-"])
            continue
        s = c["share"]
        rows.append([ch, f"{c['dm_ms']:.2f}", c.get("binds", "rigid"), c["point"],
                     *(f"{100 * s[k]:.2f} %" if s.get(k) is not None else "-" for k in ("p50_us", "p99_us", "max_us"))])
    text = format_table(["channel", "delay margin [ms]", "binding", "tightest point", "p50 share", "p99 share",
                         "max share"], rows)
    flags = b["flags"] or [f"within budget (p99 under {100 * b['budget']:g} % of every delay margin)"]
    return "timing budget: actuation delay against the delay margin\n" + text + "\n" + "\n".join(
        f"  {'FLAG: ' if b['flags'] else ''}{f}" for f in flags)


def budget_for_run(run: Any, loop: dict[str, Any], budget: float = DEFAULT_BUDGET) -> dict[str, Any] | None:
    """The timing budget of a recorded run: its scenario and controller (with the recorded
    autopilot configuration) from the metadata, its actuation delay from the step records."""
    delay = loop.get("actuation_delay")
    if delay is None or run.scenario is None:
        return None
    controller = run.run.get("label.controller")
    if controller not in ("pd", "fuzzy"):
        return {"unavailable": "the recording does not say which controller flew (label.controller)"}
    # Here, not at the top: every `hil` command imports this module for DEFAULT_BUDGET, and the
    # re-flight's imports cost a third of a second that only a review needs.
    from hil.offline.replay import recorded_setup

    try:
        scenario, config, _, _ = recorded_setup(run)  # as a re-flight reads them
        steps = loop.get("steps") or 0
        out = timing_budget(scenario, config, delay, budget, flown_s=steps / scenario.rate_hz)
    except (MarginsError, ValueError) as exc:
        return {"unavailable": str(exc)}
    out["controller"] = controller
    return out
