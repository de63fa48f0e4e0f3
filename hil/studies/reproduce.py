"""`hil reproduce`: the paper's TABLE II beside this project's numbers, Fig. 9/10, and
the studies that explain each difference (sampling rate, delay, layout, coupling inputs)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from autopilot.attitude import AutopilotConfig
from autopilot.fuzzy import MembershipLayout
from autopilot.pd import PAPER_KD_S, PAPER_KP
from hil.offline.simulate import Trajectory, simulate
from hil.plots import pyplot
from logs.plotting import save_figure
from logs.tables import format_table
from plant_server.actuator import ActuatorConfig
from plant_server.scenario import Scenario, load_scenario
from plant_server.vehicle import ModelDomainError, VehicleParams

PAPER_TABLE_II = {
    ("pd", "nominal"): {"sse": 0.134, "overshoot": 0.223},
    ("pd", "coupled"): {"sse": 0.134, "overshoot": 0.487},
    ("fuzzy", "nominal"): {"sse": 0.015, "overshoot": 0.0065},
    ("fuzzy", "coupled"): {"sse": 0.015, "overshoot": 0.025},
}
SAMPLING_RATES_HZ = (100, 250, 500, 1000, 2000, 5000, 20000)
COUPLING_COMMANDS_RAD = ((0.0, 0.0), (0.25, 0.25), (0.5, 0.0), (0.5, 0.5), (0.75, 0.0), (0.75, 0.5),
                         (1.0, 0.0), (1.0, 0.5), (0.5, 1.0))
IX_OVER_IC = (0.0, 0.02, 0.1, 0.3)
ACTUATOR_LAG_MS = tuple(range(0, 21, 2))
UNLIMITED_SWING_RAD = 1e9


def pd_closed_form_sse(params: VehicleParams = VehicleParams(), kp: float = PAPER_KP) -> float:
    """Steady-state error of the continuous PD loop for a unit step: a0 / (a0 + b kp)."""
    return params.pitch_stiffness_per_s2 / (params.pitch_stiffness_per_s2 + params.pitch_control_per_s2 * kp)


def _pitch(tr: Trajectory) -> dict[str, Any]:
    return tr.metrics()["pitch"]


def _try_pitch(scenario: Scenario, config: AutopilotConfig) -> dict[str, Any] | str:
    try:
        return _pitch(simulate(scenario, config))
    except ModelDomainError:
        return "diverged"


def run_studies() -> dict[str, Any]:
    nominal = load_scenario("paper-nominal")
    coupled = load_scenario("paper-coupled")
    pd, fuzzy = AutopilotConfig("pd"), AutopilotConfig("fuzzy")
    runs = {
        (c, case): simulate(sc, cfg)
        for c, cfg in (("pd", pd), ("fuzzy", fuzzy))
        for case, sc in (("nominal", nominal), ("coupled", coupled))
    }
    table = {f"{c}/{case}": {"paper": PAPER_TABLE_II[(c, case)], "project": _pitch(tr)}
             for (c, case), tr in runs.items()}

    rates = {}
    for rate in SAMPLING_RATES_HZ:
        # Unlimited swing: the preset's 400 rad would clip the kick kd/dt above 1 kHz.
        sc = replace(nominal, rate_hz=float(rate)).with_swing_limit(UNLIMITED_SWING_RAD)
        rates[str(rate)] = {"pd": _pitch(simulate(sc, pd)), "fuzzy": _pitch(simulate(sc, fuzzy))}
    rates_coupled = {}
    for rate in SAMPLING_RATES_HZ[:4]:  # as the rig runs it: the preset's 400 rad swing limit
        sc = replace(coupled, rate_hz=float(rate))
        rates_coupled[str(rate)] = {"pd": _try_pitch(sc, pd), "fuzzy": _try_pitch(sc, fuzzy)}
    delay = {str(d): {"pd": _pitch(simulate(nominal, pd, delay_steps=d)),
                      "fuzzy": _pitch(simulate(nominal, fuzzy, delay_steps=d))} for d in (0, 1, 2)}
    layouts = {
        "default (geometric 1/4, 1/2, 1)": MembershipLayout(),
        "uniform": MembershipLayout.uniform(),
        "geometric e, uniform de": replace(MembershipLayout(),
                                           error_rate_centers_rad_s=MembershipLayout.uniform().error_rate_centers_rad_s),
    }
    layout_study = {name: {"nominal": _pitch(simulate(nominal, AutopilotConfig("fuzzy", fuzzy_layout=lay))),
                           "coupled": _pitch(simulate(coupled, AutopilotConfig("fuzzy", fuzzy_layout=lay)))}
                    for name, lay in layouts.items()}
    commands = {}
    for yaw, roll in COUPLING_COMMANDS_RAD:
        sc = replace(coupled, command=replace(coupled.command, yaw_rad=yaw, roll_rad=roll))
        commands[f"{yaw},{roll}"] = {"pd": _try_pitch(sc, pd), "fuzzy": _try_pitch(sc, fuzzy)}
    inertia = {}
    for ratio in IX_OVER_IC:
        sc = replace(coupled, vehicle=replace(coupled.vehicle, ix_over_ic=ratio))
        inertia[str(ratio)] = {"pd": _try_pitch(sc, pd), "fuzzy": _try_pitch(sc, fuzzy)}
    no_earth = replace(coupled, coupling=replace(coupled.coupling, earth_rotation=False))
    earth_effect = {c: float(abs(simulate(no_earth, cfg).angle("pitch") - runs[(c, "coupled")].angle("pitch")).max())
                    for c, cfg in (("pd", pd), ("fuzzy", fuzzy))}
    peak_over_command = {f"{c}/{case}": float(tr.angle("pitch").max() - 1.0) for (c, case), tr in runs.items()}
    lag = {}
    for tau_ms in ACTUATOR_LAG_MS:  # a hypothesis for the PD's 0.223 / 0.487: an unstated actuator lag
        lag[str(tau_ms)] = {}
        for case, sc in (("nominal", nominal), ("coupled", coupled)):
            lagged = sc if tau_ms == 0 else replace(sc, actuator=ActuatorConfig(
                servo="first_order", servo_time_constant_s=tau_ms / 1000))
            try:
                tr = simulate(lagged, pd)
            except ModelDomainError:
                lag[str(tau_ms)][case] = "diverged"
                continue
            lag[str(tau_ms)][case] = {"overshoot": _pitch(tr)["overshoot"],
                                      "peak_minus_command": float(tr.angle("pitch").max() - 1.0)}
    return {
        "table_ii": table,
        "overshoot_as_peak_minus_command": peak_over_command,
        "pd_closed_form_sse": pd_closed_form_sse(),
        "pd_gains": {"kp": PAPER_KP, "kd_s": PAPER_KD_S},
        "sampling_rate_hz": rates,
        "sampling_rate_hz_coupled": rates_coupled,
        "command_delay_steps_at_1khz": delay,
        "fuzzy_layout": layout_study,
        "coupled_yaw_roll_commands_rad": commands,
        "coupled_ix_over_ic": inertia,
        "earth_rotation_max_pitch_change_rad": earth_effect,
        "pd_first_order_actuator_lag_ms": lag,
        "_runs": runs,
    }


def _f(v: Any, digits: int = 4) -> str:
    if isinstance(v, str):
        return v
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(studies: dict[str, Any]) -> str:
    out = ["## TABLE II: paper vs this project (1 rad pitch step, fractions of the command)", ""]
    rows = []
    for key, cell in studies["table_ii"].items():
        p, m = cell["paper"], cell["project"]
        rows.append([key, _f(p["sse"]), _f(m["sse"]), _f(p["overshoot"]), _f(m["overshoot"]),
                     _f(m["overshoot_rel_final"]), _f(m["settling_time_s"], 3)])
    out += _md(["design/case", "paper sse", "project sse", "paper overshoot", "project overshoot",
                "project os/final", "settling [s]"], rows)
    out += ["", f"Closed-form sse of the continuous classical PD loop: a0/(a0 + b kp) = "
            f"{studies['pd_closed_form_sse']:.5f}.", ""]
    alt = studies["overshoot_as_peak_minus_command"]
    out += ["Overshoot read instead as (peak - command) / command: "
            + ", ".join(f"{k} {v:.4f}" for k, v in alt.items()) + ".", ""]
    out += ["## Sampling rate (paper-nominal, swing unlimited)", ""]
    out += _md(["rate [Hz]", "PD sse", "PD overshoot", "fuzzy sse", "fuzzy overshoot"],
               [[r, _f(v["pd"]["sse"]), _f(v["pd"]["overshoot"]), _f(v["fuzzy"]["sse"]), _f(v["fuzzy"]["overshoot"])]
                for r, v in studies["sampling_rate_hz"].items()])
    out += ["", "## Sampling rate, coupled case (paper-coupled, its 400 rad swing limit)", ""]

    def rate_cells(v: Any) -> list[str]:
        return [c for k in ("pd", "fuzzy") for c in (["diverged", "diverged"] if isinstance(v[k], str) else
                                                    [_f(v[k]["sse"]), _f(v[k]["overshoot"])])]

    out += _md(["rate [Hz]", "PD sse", "PD overshoot", "fuzzy sse", "fuzzy overshoot"],
               [[r, *rate_cells(v)] for r, v in studies["sampling_rate_hz_coupled"].items()])
    out += ["", "## Command delay at 1 kHz (paper-nominal)", ""]
    out += _md(["delay [periods]", "PD sse", "PD overshoot", "fuzzy sse", "fuzzy overshoot"],
               [[d, _f(v["pd"]["sse"]), _f(v["pd"]["overshoot"]), _f(v["fuzzy"]["sse"]), _f(v["fuzzy"]["overshoot"])]
                for d, v in studies["command_delay_steps_at_1khz"].items()])
    out += ["", "## Fuzzy membership layout", ""]
    out += _md(["layout", "nominal sse", "nominal overshoot", "coupled sse", "coupled overshoot"],
               [[n, _f(v["nominal"]["sse"]), _f(v["nominal"]["overshoot"]), _f(v["coupled"]["sse"]),
                 _f(v["coupled"]["overshoot"])] for n, v in studies["fuzzy_layout"].items()])

    def cells(v: Any) -> list[str]:
        return [_f(v) if isinstance(v, str) else _f(v["overshoot"]) for v in (v["pd"], v["fuzzy"])] + \
               [_f(v["pd"]) if isinstance(v["pd"], str) else _f(v["pd"]["sse"]),
                _f(v["fuzzy"]) if isinstance(v["fuzzy"], str) else _f(v["fuzzy"]["sse"])]

    out += ["", "## Coupled case: unstated yaw/roll commands (I_x/I_c = 0.02)", ""]
    out += _md(["yaw, roll [rad]", "PD overshoot", "fuzzy overshoot", "PD sse", "fuzzy sse"],
               [[k, *cells(v)] for k, v in studies["coupled_yaw_roll_commands_rad"].items()])
    out += ["", "## Coupled case: unstated I_x/I_c (yaw 0.75, roll 0.5 rad)", ""]
    out += _md(["I_x/I_c", "PD overshoot", "fuzzy overshoot", "PD sse", "fuzzy sse"],
               [[k, *cells(v)] for k, v in studies["coupled_ix_over_ic"].items()])
    out += ["", "## Hypothesis: an unstated first-order actuator lag (classical PD)", ""]

    def lag_cells(v: Any) -> list[str]:
        return ["diverged", "diverged"] if isinstance(v, str) else [_f(v["overshoot"]), _f(v["peak_minus_command"])]

    out += _md(["tau [ms]", "nominal (peak-final)/cmd", "nominal (peak-cmd)/cmd", "coupled (peak-final)/cmd",
                "coupled (peak-cmd)/cmd"],
               [[k, *lag_cells(v["nominal"]), *lag_cells(v["coupled"])]
                for k, v in studies["pd_first_order_actuator_lag_ms"].items()])
    out += ["", "The paper: 0.223 nominal, 0.487 coupled.", ""]
    e = studies["earth_rotation_max_pitch_change_rad"]
    out += ["", f"Earth rotation, paper-coupled: max |pitch change| = {e['pd']:.2e} rad (PD), "
            f"{e['fuzzy']:.2e} rad (fuzzy).", ""]
    return "\n".join(out)


def _md(headers: list[str], rows: list[list[Any]]) -> list[str]:
    return ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)] + \
           ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def figure(studies: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    runs = studies["_runs"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    panels = (("pd", "Classical PD (cf. paper Fig. 9)"), ("fuzzy", "Fuzzy PD (cf. paper Fig. 10)"))
    for ax, (c, title) in zip(axes, panels):
        ax.plot(runs[(c, "nominal")].t_s, runs[(c, "nominal")].angle("pitch"), "-", label="nominal")
        ax.plot(runs[(c, "coupled")].t_s, runs[(c, "coupled")].angle("pitch"), ":", linewidth=2, label="coupled")
        ax.axhline(1.0, color="k", linewidth=0.8, alpha=0.5, label="command")
        ax.set_title(title)
        ax.set_xlabel("time [s]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    axes[0].set_ylabel("pitch angle theta [rad]")
    save_figure(fig, path, dpi=110)


def reproduce(out_dir: Path) -> tuple[dict[str, Any], dict[str, Path]]:
    """Run every study and write the markdown, JSON and figure into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    studies = run_studies()
    paths = {"markdown": out_dir / "reproduction.md", "json": out_dir / "reproduction.json",
             "figure": out_dir / "fig-9-10.png"}
    paths["markdown"].write_text(markdown(studies), encoding="utf-8")
    public = {k: v for k, v in studies.items() if not k.startswith("_")}
    paths["json"].write_text(json.dumps(public, indent=2, allow_nan=False), encoding="utf-8")
    figure(studies, paths["figure"])
    return studies, paths


def summary_table(studies: dict[str, Any]) -> str:
    rows = [[k, _f(c["paper"]["sse"]), _f(c["project"]["sse"]), _f(c["paper"]["overshoot"]),
             _f(c["project"]["overshoot"])] for k, c in studies["table_ii"].items()]
    return format_table(["design/case", "paper sse", "sse", "paper overshoot", "overshoot"], rows)

