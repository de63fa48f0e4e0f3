"""`hil realism [--out DIR]`: what each realism effect does to the paper's two controllers.

Each effect of `realistic-flight` is switched on alone on `realistic-gimbal` (the same
commands and swing limit, ideal otherwise), then all together, then the servo rate limit
is scanned. Every row is `hil simulate` of that scenario: step metrics on the true
attitude, time in the rate and position limits. Writes DIR/realism.md, DIR/realism.json
and DIR/realistic-flight.png.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from autopilot.attitude import AutopilotConfig
from hil.offline.simulate import Trajectory, simulate
from hil.plots import pyplot, save_figure
from plant_server.actuator import ActuatorConfig
from plant_server.scenario import Scenario, load_scenario
from plant_server.vehicle import ModelDomainError

RATE_LIMITS_RAD_S = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
CONTROLLERS = ("pd", "fuzzy")


def cases() -> dict[str, Scenario]:
    base, full = load_scenario("realistic-gimbal"), load_scenario("realistic-flight")
    a = full.actuator
    out = {
        "ideal (realistic-gimbal)": base,
        "transport delay 1 period": replace(base, actuator=ActuatorConfig(delay_periods=a.delay_periods)),
        "first-order servo 10 ms": replace(base, actuator=ActuatorConfig(servo="first_order")),
        "second-order servo 70 rad/s, 0.7": replace(base, actuator=replace(a, rate_limit_rad_s=None, dead_band_rad=0.0,
                                                                            delay_periods=0)),
        f"... + rate limit {a.rate_limit_rad_s:g} rad/s": replace(base, actuator=replace(a, dead_band_rad=0.0,
                                                                                           delay_periods=0)),
        "sensors (noise, bias, integrated attitude, delay)": replace(base, sensors=full.sensors),
        "disturbance (gust, turbulence)": replace(base, disturbance=full.disturbance),
        "coefficient schedule": replace(base, schedule=full.schedule),
        "all (realistic-flight)": full,
    }
    for r in RATE_LIMITS_RAD_S:
        out[f"scan: second-order servo, rate limit {r:g} rad/s"] = replace(
            base, actuator=replace(a, rate_limit_rad_s=r, dead_band_rad=0.0, delay_periods=0))
    return out


def _row(tr: Trajectory) -> dict[str, Any]:
    m = tr.metrics()["pitch"]
    lim = tr.limit_time_s()["pitch"]
    return {"sse": m["sse"], "overshoot": m["overshoot"], "settling_time_s": m["settling_time_s"],
            "rate_limit_s": lim["rate_limit_s"], "position_limit_s": lim["position_limit_s"]}


def run_study() -> tuple[dict[str, dict[str, Any]], dict[str, Trajectory]]:
    rows: dict[str, dict[str, Any]] = {}
    flights: dict[str, Trajectory] = {}
    for name, sc in cases().items():
        rows[name] = {}
        for c in CONTROLLERS:
            try:
                tr = simulate(sc, AutopilotConfig(c))
            except ModelDomainError:
                rows[name][c] = "diverged"
                continue
            rows[name][c] = _row(tr)
            if name.startswith("all"):
                flights[c] = tr
    return rows, flights


def _f(v: Any, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(rows: dict[str, dict[str, Any]]) -> str:
    head = ("| case (pitch channel) | PD sse | PD overshoot | PD settle [s] | PD in rate / position limit [s] "
            "| fuzzy sse | fuzzy overshoot | fuzzy settle [s] | fuzzy in rate / position limit [s] |")
    out = [head, "|" + "---|" * 9]
    for name, r in rows.items():
        cells = [name]
        for c in CONTROLLERS:
            v = r[c]
            if isinstance(v, str):
                cells += [v, "", "", ""]
            else:
                cells += [_f(v["sse"]), _f(v["overshoot"]), _f(v["settling_time_s"], 3),
                          f"{v['rate_limit_s']:.3f} / {v['position_limit_s']:.3f}"]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def figure(flights: dict[str, Trajectory], path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for col, (ch, idx) in enumerate((("pitch", 0), ("yaw", 1), ("roll", 2))):
        for c, style in (("pd", "-"), ("fuzzy", "--")):
            tr = flights.get(c)
            if tr is None:
                continue
            axes[0, col].plot(tr.t_s, tr.angle(ch), style, label=f"{c} (true)")
            axes[1, col].plot(tr.t_s, tr.command[:, idx], style, label=f"{c} achieved")
        ref = next(iter(flights.values())).reference[idx]
        axes[0, col].axhline(ref, color="k", linewidth=0.8, alpha=0.5)
        axes[0, col].set_title(f"{ch}: attitude [rad]")
        axes[1, col].set_title(f"{ch}: swing achieved [rad]")
        axes[1, col].set_xlabel("time [s]")
        for ax in axes[:, col]:
            ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="lower right")
    axes[1, 0].legend(loc="upper right")
    fig.suptitle("hil simulate --scenario realistic-flight")
    save_figure(fig, path, dpi=100)


def write_study(out_dir: Path) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, flights = run_study()
    paths = {"markdown": out_dir / "realism.md", "json": out_dir / "realism.json",
             "figure": out_dir / "realistic-flight.png"}
    paths["markdown"].write_text(markdown(rows), encoding="utf-8")
    paths["json"].write_text(json.dumps(rows, indent=2, allow_nan=False), encoding="utf-8")
    figure(flights, paths["figure"])
    return paths
