"""PNG figures. matplotlib is an optional extra (`pip install .[plots]`), imported lazily
so the plant server and the autopilot never need it."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from logs.plotting import PlottingUnavailable, pyplot, save_figure

__all__ = ["PlottingUnavailable", "plot_attitude", "pyplot", "save_figure"]


def plot_attitude(runs: Mapping[str, Any], path: Path, title: str) -> None:
    """One panel per channel: angle against its reference for each named Trajectory."""
    plt = pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for ax, channel in zip(axes, ("pitch", "yaw", "roll")):
        for label, tr in runs.items():
            ax.plot(tr.t_s, tr.angle(channel), label=label)
        ref = next(iter(runs.values())).reference[("pitch", "yaw", "roll").index(channel)]
        ax.axhline(ref, color="k", linestyle=":", linewidth=1, label="reference")
        ax.set_ylabel(f"{channel} [rad]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    save_figure(fig, path, dpi=110)
