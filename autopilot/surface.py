"""The fuzzy rule surface F(e, de) of TABLE I, for inspection: points, CSV grid, picture."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from autopilot.fuzzy import TABLE_I, MembershipLayout, fuzzy_surface


def surface_points(layout: MembershipLayout, points: list[tuple[float, float]]) -> list[dict[str, float]]:
    return [{"e": e, "de": de, "u": fuzzy_surface(layout, TABLE_I, e, de)} for e, de in points]


def surface_grid(layout: MembershipLayout, n_e: int = 61, n_de: int = 61,
                 margin: float = 0.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F on a grid a little wider than the universes, so the clamping shows."""
    e_lo, e_hi = layout.error_centers_rad[0], layout.error_centers_rad[-1]
    d_lo, d_hi = layout.error_rate_centers_rad_s[0], layout.error_rate_centers_rad_s[-1]
    e = np.linspace(e_lo - margin * (e_hi - e_lo) / 2, e_hi + margin * (e_hi - e_lo) / 2, n_e)
    de = np.linspace(d_lo - margin * (d_hi - d_lo) / 2, d_hi + margin * (d_hi - d_lo) / 2, n_de)
    u = np.array([[fuzzy_surface(layout, TABLE_I, float(x), float(y)) for y in de] for x in e])
    return e, de, u


def write_csv(layout: MembershipLayout, path: Path) -> None:
    e, de, u = surface_grid(layout)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["e_rad", "de_rad_s", "u_rad"])
        for i, x in enumerate(e):
            for j, y in enumerate(de):
                w.writerow([f"{x:.6g}", f"{y:.6g}", f"{u[i, j]:.6g}"])


def write_png(layout: MembershipLayout, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("--png needs matplotlib: pip install matplotlib") from None
    e, de, u = surface_grid(layout)
    E, D = np.meshgrid(e, de, indexing="ij")
    fig = plt.figure(figsize=(12, 5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.plot_surface(D, E, u, cmap="coolwarm", linewidth=0, antialiased=True)
    ax3.set_xlabel("de/dt [rad/s]")
    ax3.set_ylabel("e = angle - reference [rad]")
    ax3.set_zlabel("u = swing angle [rad]")
    ax3.set_title("TABLE I rule surface F(e, de)")
    ax = fig.add_subplot(1, 2, 2)
    cs = ax.contourf(D, E, u, levels=np.arange(-22.5, 23, 3), cmap="coolwarm", extend="both")
    fig.colorbar(cs, ax=ax, label="u [rad]")
    for c in layout.error_centers_rad:
        ax.axhline(c, color="k", linewidth=0.5, alpha=0.4)
    for c in layout.error_rate_centers_rad_s:
        ax.axvline(c, color="k", linewidth=0.5, alpha=0.4)
    ax.set_xlabel("de/dt [rad/s]")
    ax.set_ylabel("e [rad]")
    ax.set_title("map (lines: set centres; outside them inputs clamp)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
