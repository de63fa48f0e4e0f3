"""The figures of `hil review --plots DIR`: one run, or two overlaid with --compare."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from logs.loop_metrics import CHANNEL_ANGLE, CHANNEL_DEFLECTION, TIMELINE_KINDS, latencies_ns, reference
from logs.plotting import pyplot, save_figure
from logs.recording import RunData

EVENT_STYLE = {"failsafe_engaged": ("tab:red", "-"), "failsafe_cleared": ("tab:green", "-"),
               "watchdog_stale": ("tab:orange", ":"), "late_command": ("tab:olive", ":"),
               "command_timeout": ("tab:orange", "--"),
               "heartbeat_lost": ("tab:purple", "--"), "heartbeat_recovered": ("tab:purple", ":"),
               "model_domain_error": ("black", "-"), "autopilot_connected": ("tab:gray", ":")}


def _label(run: RunData) -> str:
    r = run.run
    name = run.scenario["name"] if run.scenario else run.path.stem
    parts = [name, r.get("label.controller", ""), r.get("transport", ""), r.get("mode", "")]
    return " ".join(p for p in parts if p) or run.path.stem


def _sim_t(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(run.states["seq"])
    return order, run.states["sim_time_us"][order] * 1e-6


def _t0(run: RunData) -> int:
    return int(run.states["tx_ns"].min()) if len(run.states["tx_ns"]) else 0


def _mark_events(ax: object, run: RunData, t_of_ns: object) -> None:
    seen = set()
    for e in run.events:
        kind = e.get("kind")
        if kind not in TIMELINE_KINDS or kind == "autopilot_connected":
            continue
        color, style = EVENT_STYLE.get(kind, ("gray", ":"))
        ax.axvline(t_of_ns(e["log_time"]), color=color, linestyle=style, linewidth=1,  # type: ignore[attr-defined]
                   label=kind if kind not in seen else None)
        seen.add(kind)


def _sim_time_of(run: RunData):
    """Map a log time (ns) to the sim time of the state sent nearest before it."""
    tx = run.states["tx_ns"]
    order = np.argsort(tx)
    tx_sorted, sim = tx[order], run.states["sim_time_us"][order] * 1e-6

    def f(log_ns: int) -> float:
        i = int(np.clip(np.searchsorted(tx_sorted, log_ns) - 1, 0, len(tx_sorted) - 1)) if len(tx_sorted) else 0
        return float(sim[i]) if len(sim) else 0.0

    return f


def write_plots(runs: list[RunData], out_dir: Path) -> list[Path]:
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for ax, (ch, field) in zip(axes, CHANNEL_ANGLE.items()):
        for i, run in enumerate(runs):
            if not len(run.states["seq"]):
                continue
            order, t = _sim_t(run)
            ax.plot(t, run.states[field][order], label=_label(run), linestyle="-" if i == 0 else "--")
            ref = reference(run)
            if ref is not None and i == 0:
                ax.axhline(ref[list(CHANNEL_ANGLE).index(ch)], color="k", linestyle=":", linewidth=1,
                           label="reference")
            if i == 0:
                _mark_events(ax, run, _sim_time_of(run))
        ax.set_ylabel(f"{ch} [rad]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
    axes[-1].set_xlabel("simulated time [s]")
    fig.suptitle("Attitude against the reference (events marked)")
    paths.append(save_figure(fig, out_dir / "attitude.png"))

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for ax, field in zip(axes, CHANNEL_DEFLECTION.values()):
        for i, run in enumerate(runs):
            st = run.steps
            if not len(st["seq"]):
                continue
            ax.plot(st["sim_time_us"] * 1e-6, st[field], label=_label(run), linestyle="-" if i == 0 else "--",
                    drawstyle="steps-post")
        scenario = runs[0].scenario
        if scenario is not None:
            lim = scenario["actuator"]["swing_limit_rad"]
            peak = max((float(np.max(np.abs(r.steps[field]))) for r in runs if len(r.steps[field])), default=0.0)
            if lim <= 2 * peak:
                for sign in (1, -1):
                    ax.axhline(sign * lim, color="tab:red", linestyle=":", linewidth=1,
                               label="swing limit" if sign == 1 else None)
        ax.set_ylabel(f"{field.replace('_rad', '')} [rad]")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("simulated time [s]")
    fig.suptitle("Swing deflections as applied by the plant (symmetric log scale)")
    paths.append(save_figure(fig, out_dir / "swing.png"))

    fig, ax = plt.subplots(figsize=(9, 4.5))
    for run in runs:
        lat = latencies_ns(run) / 1e3
        if lat.size and lat.max() > 0:
            bins = np.logspace(np.log10(max(lat.min(), 1.0)), np.log10(lat.max() * 1.01), 60)
            ax.hist(lat, bins=bins, alpha=0.6, label=f"{_label(run)} (p50 {np.median(lat):.0f} us)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("loop latency: command received - state sent [us]")
    ax.set_ylabel("samples")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.set_title("Loop latency per sample")
    paths.append(save_figure(fig, out_dir / "latency_histogram.png"))

    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, run in enumerate(runs):
        tx = np.sort(run.states["tx_ns"])
        if tx.size < 3:
            continue
        period = np.diff(tx) / 1e3
        t = (tx[1:] - tx[0]) / 1e9
        ax.plot(t, period - np.median(period), linewidth=0.6, label=f"{_label(run)}: state period - median",
                alpha=0.9 if i == 0 else 0.6)
        if i == 0:
            t0 = int(tx[0])
            _mark_events(ax, run, lambda ns, t0=t0: (ns - t0) / 1e9)
    ax.set_xlabel("wall time since the first state [s]")
    ax.set_ylabel("period deviation [us]")
    ax.set_yscale("symlog", linthresh=10.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("Period jitter of the state stream (events marked)")
    paths.append(save_figure(fig, out_dir / "period_jitter.png"))
    return paths


