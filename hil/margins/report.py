"""`hil margins`: the tables, the amplitude study of the fuzzy PD and the plots."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from hil.margins.analysis import loop_for_plot
from hil.margins.controller_response import loop_controllers
from hil.margins.linear_plant import plant_response, schedule_points
from hil.margins.loop import analysis_grid, broken_loop, margins_of
from hil.margins.modes import binding, binding_delay_margin_ms, rigid_body
from logs.plotting import save_figure
from logs.tables import format_table
from plant_server.scenario import Scenario
from rig_support.axes import CHANNELS

AMPLITUDES_RAD = (1e-3, 0.01, 0.05, 0.1, 0.2, 0.5, 1.0)


def _f(v: float | None, digits: int = 1) -> str:
    return "-" if v is None else (("inf" if v > 0 else "-inf") if math.isinf(v) else f"{v:.{digits}f}")


def format_rows(rows: list[dict[str, Any]]) -> str:
    out = []
    for r in rows:
        slopes = r.get("slopes")
        out.append([r["controller"], r["point"], r["channel"],
                    f"{_f(r['gm_db'])} @ {_f(r['gm_w_rad_s'], 0)}", f"{_f(r['pm_deg'])} @ {_f(r['pc_w_rad_s'], 1)}",
                    _f(r["dm_ms"], 2), "-" if r["disk_alpha"] is None else
                    f"{r['disk_alpha']:.2f} ({_f(r['disk_gm_db'])} dB, {_f(r['disk_pm_deg'])} deg)",
                    "-" if slopes is None else _f(slopes["dm_ms"], 2),
                    "stable" if r["stable"] else f"UNSTABLE (|z| {r['closed_loop_radius']:.4f})"])
    return format_table(["controller", "frozen time", "channel", "GM [dB] @ [rad/s]", "PM [deg] @ [rad/s]",
                         "DM [ms]", "disk margin", "DM slopes [ms]", "small-signal loop"], out)


def format_modes(rows: list[dict[str, Any]]) -> str | None:
    """The structural modes' verdicts, one line per (controller, point, channel, mode)."""
    out = []
    for r in rows:
        for md in r.get("modes", []):
            margin = {"gain-stabilised": f"{_f(md['attenuation_db'])} dB below 0 dB",
                      "phase-stabilised": f"PM {_f(md['pm_deg'])} deg @ {_f(md['crossing_w_rad_s'], 1)}"
                      if md["pm_deg"] is not None else "above 0 dB across its band"}.get(md["status"], "-")
            peak = "-" if md["peak_db"] is None else f"{md['peak_db']:.1f} @ {md['peak_w_rad_s']:.0f}"
            out.append([r["controller"], r["point"], r["channel"], f"{md['kind']} {md['frequency_rad_s']:g}",
                        md["status"], peak, margin,
                        _f(md["dm_ms"], 2) if md["status"] == "phase-stabilised" else "-"])
    if not out:
        return None
    binds = [[r["controller"], r["point"], r["channel"], _f(binding(r)[0], 2), binding(r)[1]]
             for r in rows if r.get("modes") is not None]
    return ("structural modes (the loop with them in; the rigid margins above: the loop with them out, the "
            "filters in):\n" + format_table(["controller", "frozen time", "channel", "mode [rad/s]", "verdict",
                                             "loop peak [dB] @ [rad/s]", "margin", "DM [ms]"], out)
            + "\nthe delay margin that binds:\n"
            + format_table(["controller", "frozen time", "channel", "DM [ms]", "binding"], binds))


def amplitude_study(scenario: Scenario, config: AutopilotConfig, channel: int = 0,
                    amplitudes: tuple[float, ...] = AMPLITUDES_RAD) -> list[dict[str, Any]]:
    """The fuzzy PD's margins with its describing function at error amplitude A (first
    schedule point): how much delay the loop bears as the error grows. The rigid margins as
    `analyse` reads them (its grid, the structural filters in, the modes out), so each row is
    analyse's at that amplitude."""
    w = analysis_grid(scenario)
    p = plant_response(rigid_body(scenario), w, schedule_points(scenario)[0][1])
    rows = []
    for a in amplitudes:
        c = loop_controllers(config, w, scenario.rate_hz, amplitude_rad=a)
        rows.append({"amplitude_rad": a, **margins_of(broken_loop(p, c, channel), w).as_dict()})
    return rows


def format_amplitudes(rows: list[dict[str, Any]], channel: str) -> str:
    return format_table(["error amplitude [rad]", "GM [dB]", "PM [deg]", "crossover [rad/s]", "DM [ms]"],
                        [[f"{r['amplitude_rad']:g}", _f(r["gm_db"]), _f(r["pm_deg"]), _f(r["pc_w_rad_s"]),
                          _f(r["dm_ms"], 2)] for r in rows]) + f"\n(the fuzzy PD's {channel} loop, describing function)"


def format_time_domain(td: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    judged = td["channels_judged"]
    dm = [d for r in rows if r["channel"] in judged and (d := binding_delay_margin_ms(r)) is not None]
    gm = [r["gm_db"] for r in rows if r["channel"] in judged and r["gm_db"] is not None]
    lines = [f"time domain (batch engine, {td['run_s']:.1f} s runs, judged on {', '.join(judged)} by "
             f"{td.get('judged_by', 'the envelope')}):",
             f"  delay: stable at {_f(td['delay_stable_ms'], 2)} ms, envelope grows at "
             f"{_f(td['delay_unstable_ms'], 2)} ms; frequency domain: {_f(min(dm), 2) if dm else '-'} ms"]
    if "gain_stable_db" in td:
        lines.append(f"  gain: stable at {_f(td['gain_stable_db'], 2)} dB, grows at {_f(td['gain_unstable_db'], 2)} dB "
                     f"({td['gain_sweep_note']}); frequency domain: {_f(min(gm), 2) if gm else '-'} dB")
    return "\n".join(lines)


def write_plots(scenario: Scenario, configs: list[AutopilotConfig], rows: list[dict[str, Any]],
                out: Path) -> list[Path]:
    """Bode plots of each broken loop (first schedule point), gain and phase margins marked."""
    from logs.plotting import pyplot

    plt = pyplot()
    out.mkdir(parents=True, exist_ok=True)
    written = []
    t0 = schedule_points(scenario)[0][1]
    for config in configs:
        fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
        for i, ch in enumerate(CHANNELS):
            w, loop = loop_for_plot(scenario, config, i, t0)
            mag, ph = 20 * np.log10(np.abs(loop)), np.degrees(np.unwrap(np.angle(loop)))
            axes[0, i].semilogx(w, mag)
            axes[0, i].axhline(0.0, color="grey", lw=0.8)
            axes[1, i].semilogx(w, ph)
            axes[1, i].axhline(-180.0, color="grey", lw=0.8)
            r = next(x for x in rows if x["channel"] == ch and x["controller"] == config.controller)
            if r["pc_w_rad_s"]:
                axes[0, i].axvline(r["pc_w_rad_s"], color="tab:green", ls="--", lw=0.8)
                axes[1, i].axvline(r["pc_w_rad_s"], color="tab:green", ls="--", lw=0.8,
                                   label=f"PM {_f(r['pm_deg'])} deg, DM {_f(r['dm_ms'], 1)} ms")
            if r["gm_w_rad_s"]:
                axes[0, i].axvline(r["gm_w_rad_s"], color="tab:red", ls="--", lw=0.8,
                                   label=f"GM {_f(r['gm_db'])} dB")
            axes[0, i].set_title(f"{ch}: L(e^jwT), {config.controller}")
            axes[1, i].set_xlabel("w [rad/s]")
            for ax in axes[:, i]:
                ax.grid(True, which="both", alpha=0.3)
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=7)
        axes[0, 0].set_ylabel("|L| [dB]")
        axes[1, 0].set_ylabel("arg L [deg]")
        structure = "; the loop with the structure in, the rigid margins marked" if scenario.structure.active else ""
        fig.suptitle(f"hil margins: {scenario.name} at {scenario.rate_hz:g} Hz ({schedule_points(scenario)[0][0]}"
                     f"{structure})")
        path = out / f"margins-{scenario.name}-{config.controller}.png"
        save_figure(fig, path, dpi=110)
        written.append(path)
        if scenario.structure.active:
            written.append(_nichols(plt, scenario, config, rows, t0, out))
    return written


def _nichols(plt: Any, scenario: Scenario, config: AutopilotConfig, rows: list[dict[str, Any]], t0: float,
             out: Path) -> Path:
    """A Nichols chart per channel with the structure in the loop: gain against phase (wrapped
    to [-360, 0)), the critical point at (-180, 0 dB), each mode's peak marked with its verdict."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 5), sharey=True)
    for i, ch in enumerate(CHANNELS):
        w, loop = loop_for_plot(scenario, config, i, t0)
        ax = axes[i]
        phase, gain = np.degrees(np.angle(loop)) % 360.0 - 360.0, 20 * np.log10(np.abs(loop))
        jumps = np.flatnonzero(np.abs(np.diff(phase)) > 180.0) + 1  # the wrap: no line across the chart
        ax.plot(np.insert(phase, jumps, np.nan), np.insert(gain, jumps, np.nan), lw=0.9)
        ax.plot([-180.0], [0.0], "r+", ms=12, mew=2)
        r = next(x for x in rows if x["channel"] == ch and x["controller"] == config.controller)
        for md in r.get("modes", []):
            k = int(np.argmin(np.abs(w - md["peak_w_rad_s"])))
            ax.annotate(f"{md['kind']} {md['frequency_rad_s']:g}: {md['status']}",
                        (np.degrees(np.angle(loop[k])) % 360.0 - 360.0, 20 * np.log10(np.abs(loop[k]))), fontsize=7)
        ax.set_xlim(-360.0, 0.0)
        ax.set_ylim(-60.0, 60.0)
        ax.set_title(f"{ch}: Nichols, {config.controller}")
        ax.set_xlabel("arg L [deg]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("|L| [dB]")
    fig.suptitle(f"hil margins: {scenario.name}, the structure in the loop ({schedule_points(scenario)[0][0]})")
    path = out / f"nichols-{scenario.name}-{config.controller}.png"
    save_figure(fig, path, dpi=110)
    return path


def format_limit_cycle(lc: dict[str, Any]) -> str:
    pred, sim = lc["predicted"], lc["simulated"]
    lines = ["\nthe small-signal loop is unstable: the oscillation grows until the stop and the rate limit hold it "
             f"(pitch; {pred['note']}):"]
    cycle = pred.get("cycle")
    if cycle is None:
        lines.append(f"  predicted: {pred.get('verdict', 'no phase crossover found')}")
    else:
        lines.append(f"  predicted: a limit cycle of {cycle['amplitude_rad']:.3f} rad at "
                     f"{cycle['frequency_hz']:.2f} Hz ({cycle['w_rad_s']:.2f} rad/s) about an error of "
                     f"{cycle['bias_rad']:+.3f} rad")
    if "diverged" in sim:
        lines.append(f"  simulated (hil simulate, {sim['run_s']:g} s): left the model's domain: {sim['diverged']}")
        return "\n".join(lines)
    lines.append(f"  simulated (hil simulate, {sim['run_s']:g} s, second half): {sim['amplitude_rad']:.3f} rad at "
                 f"{sim['frequency_hz']:.2f} Hz")
    if cycle is not None:
        lines.append(f"  frequency error {100 * (cycle['frequency_hz'] / sim['frequency_hz'] - 1):+.0f} %, "
                     f"amplitude error {100 * (cycle['amplitude_rad'] / sim['amplitude_rad'] - 1):+.0f} %")
    return "\n".join(lines)


def format_rig(rig: dict[str, Any]) -> str:
    rows = [[r["mode"], f"{r['delay_asked_ms']:.2f}", _f(r["actuation_delay_p50_ms"], 2),
             f"{'grows' if r['grows'] else 'decays'} ({_f(r.get('sigma_per_s'), 3)})",
             f"{'grows' if r['expected_to_grow'] else 'decays'} ({_f(r.get('reflown_sigma_per_s'), 3)}, "
             f"{r.get('expected_from', 'median delay')})", _f(r.get("model_sigma_per_s"), 3),
             "yes" if r["agrees"] else "NO", str(r["stale_after_periods"])] for r in rig["runs"]]
    how = ("the growth rate [1/s] of the bending as sensed" if rig.get("judged_by") == "bending"
           else "the decay rate sigma [1/s] of its peaks")
    return (f"the rig around the delay margin ({rig['boundary_ms']:.2f} ms, {rig.get('binding', 'rigid')}; judged from "
            f"each recording by {how}):\n"
            + format_table(["mode", "delay asked [ms]", "actuation delay p50 [ms]", "flown (sigma)",
                            "model at the delays flown (sigma)", "model at the p50 delay: sigma", "agrees",
                            "watchdog raised to [periods]"], rows))


def format_measured(r: dict[str, Any]) -> str:
    rows = [[f"{f['w_rad_s']:.1f}", f"{f['measured_db']:.2f}", f"{f['analysis_db']:.2f}",
             f"{f['measured_db'] - f['analysis_db']:+.3f}", f"{f['measured_deg']:.2f}", f"{f['analysis_deg']:.2f}",
             f"{(f['measured_deg'] - f['analysis_deg'] + 180) % 360 - 180:+.3f}"] for f in r["frequencies"]]
    mm, an = r["measured"], r["analysis"]
    return (f"the pitch loop measured in the rig (lockstep, MAVLink; a multisine of {r['amplitude_rad']:g} rad per "
            f"sine at the plant's pitch command, {r['window_s']:g} s after {r['settle_s']:g} s):\n"
            + format_table(["w [rad/s]", "|L| measured [dB]", "analysis [dB]", "diff", "arg L measured [deg]",
                            "analysis [deg]", "diff"], rows)
            + f"\n  from the measurement: PM {_f(mm['pm_deg'], 2)} deg at {_f(mm['pc_w_rad_s'], 2)} rad/s, DM "
              f"{_f(mm['dm_ms'], 2)} ms, GM {_f(mm['gm_db'], 2)} dB at {_f(mm['gm_w_rad_s'], 0)} rad/s"
            + f"\n  analysis:             PM {_f(an['pm_deg'], 2)} deg at {_f(an['pc_w_rad_s'], 2)} rad/s, DM "
              f"{_f(an['dm_ms'], 2)} ms, GM {_f(an['gm_db'], 2)} dB at {_f(an['gm_w_rad_s'], 0)} rad/s")
