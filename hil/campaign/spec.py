"""Campaign files: a base scenario, controllers, seeded dispersions of any scenario key, and
requirements on the metrics. Strictly validated: one line naming file and key, before
anything runs.

Each drawn value has its own random stream, from numpy's SeedSequence keyed by (campaign
seed, case index, parameter name), so a draw never depends on the engine, the batch, the
order of completion, the number of runs or the other parameters.
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.attitude import CONTROLLER_KINDS, AutopilotConfig
from autopilot.config import ConfigError, autopilot_config_from_data
from autopilot.fuzzy import MembershipLayout
from autopilot.pd import PDGains
from logs.step_metrics import METRIC_NAMES
from plant_server.scenario import (
    _SCHEMA,
    MODE_ENTRY,
    Scenario,
    ScenarioError,
    load_scenario,
    read_config_text,
    scenario_from_dict,
)
from rig_support.axes import CHANNELS

CASE_METRICS = (*METRIC_NAMES, "rate_limit_s", "position_limit_s")
METRICS = (*(f"{ch}.{m}" for ch in CHANNELS for m in CASE_METRICS), "swing.peak_rad")
# Stability margins per case (hil/margins/analysis.py), computed when `margins = true` or a requirement asks.
MARGIN_METRICS = tuple(f"{ch}.{m}" for ch in CHANNELS for m in ("gm_db", "pm_deg", "dm_ms"))
AUTOPILOT_KEYS = {"autopilot.pd.kp": "pos", "autopilot.pd.kd_s": "nonneg",
                  "autopilot.pd.derivative_filter_tau_s": "nonneg",
                  "autopilot.fuzzy.error_scale": "pos", "autopilot.fuzzy.error_rate_scale": "pos"}
DISTRIBUTIONS = ("normal", "uniform", "truncnormal", "choice", "integers")
TOP_KEYS = ("name", "description", "scenario", "controllers", "runs", "seed", "batch_size", "margins",
            "autopilot", "dispersions", "requirements")
# With bending modes: how fast the bending as sensed grew (logs/structure_growth.py), per lateral channel.
STRUCTURE_METRICS = ("pitch.bending_growth_per_s", "yaw.bending_growth_per_s")


def _mode_entry(name: str) -> re.Match[str] | None:
    """vehicle.bending.pitch.frequency_rad_s[0]: one entry of a mode list (scenario's MODE_ENTRY)."""
    return MODE_ENTRY.match(name.removeprefix("vehicle.")) if name.startswith("vehicle.") else None


class SpecError(ValueError):
    """A campaign file that cannot be used; the message is one line for the user."""


def dispersible_keys() -> dict[str, str]:
    keys = {f"{section}.{key}": kind for section, table in _SCHEMA.items() for key, kind in table.items()
            if kind not in ("fault_list",)}
    keys["vehicle.schedule.start_time_s"] = "any"
    return {**keys, **AUTOPILOT_KEYS}


def _key_id(name: str) -> int:
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")


@dataclass(frozen=True)
class Distribution:
    kind: str
    params: dict[str, Any]

    def draw(self, rng: np.random.Generator, base: Any) -> Any:
        p = self.params
        if self.kind == "uniform":
            return float(rng.uniform(p["low"], p["high"]))
        if self.kind == "normal":
            if "mean_pct" in p:
                return float(base * (1.0 + p["mean_pct"] / 100.0) + abs(base) * p["sd_pct"] / 100.0 *
                             rng.standard_normal())
            return float(p["mean"] + p["sd"] * rng.standard_normal())
        if self.kind == "truncnormal":
            for _ in range(100_000):  # rejection: the stream is the case's own, so still reproducible
                v = p["mean"] + p["sd"] * rng.standard_normal()
                if p["low"] <= v <= p["high"]:
                    return float(v)
            raise SpecError(f"truncnormal {p}: no draw inside its bounds in 100000 tries")
        if self.kind == "choice":
            return p["values"][int(rng.integers(len(p["values"])))]
        return int(rng.integers(p["low"], p["high"] + 1))  # integers, both ends included


@dataclass(frozen=True)
class Requirement:
    metric: str
    max: float | None = None
    min: float | None = None

    def passes(self, value: float | None) -> bool:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return False
        return (self.max is None or value <= self.max) and (self.min is None or value >= self.min)

    def margin(self, value: float | None) -> float:
        """How far inside (positive) or outside (negative) the bound a value is."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return -math.inf
        m = math.inf
        if self.max is not None:
            m = min(m, self.max - value)
        if self.min is not None:
            m = min(m, value - self.min)
        return m


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    scenario: str
    base: Scenario
    controllers: tuple[str, ...]
    runs: int
    seed: int
    dispersions: dict[str, Distribution]
    requirements: dict[str, Requirement]
    batch_size: int = 1024
    source: str = field(default="<spec>", compare=False)
    text: str = field(default="", compare=False)
    margins: bool = False  # compute each case's stability margins (MARGIN_METRICS)
    autopilot: dict[str, Any] = field(default_factory=dict, compare=False)  # [autopilot]: pd, fuzzy, filters

    @property
    def metrics(self) -> tuple[str, ...]:
        bent = tuple(f"{ch}.bending_growth_per_s" for ch in self.base.structure.bent_channels)
        return (*METRICS, *bent, *MARGIN_METRICS) if self.margins else (*METRICS, *bent)

    def autopilot_config(self, controller: str) -> AutopilotConfig:
        """The campaign's autopilot before its dispersions: [autopilot] (gains, layout, structural
        filters, as in the autopilot's own file) or the paper's."""
        if not self.autopilot:
            return AutopilotConfig(controller, _DEFAULT_GAINS, _DEFAULT_LAYOUT)
        return autopilot_config_from_data(self.autopilot, controller, f"{self.source}: [autopilot]")

    def with_margins(self) -> CampaignSpec:
        """The spec with `margins = true` (in its text too, so a resume computes them as well)."""
        if self.margins:
            return self
        return replace(self, margins=True, text="margins = true\n" + self.text)

    @cached_property
    def _base_dict(self) -> dict[str, Any]:
        return self.base.to_dict()

    @cached_property
    def _streams(self) -> tuple[tuple[str, Distribution, int, Any], ...]:
        """Per dispersion: name, distribution, stream key and base value (worked out once)."""
        gains = self.autopilot_config("pd").pd_gains
        return tuple((name, dist, _key_id(name), _base_value(self._base_dict, name, gains))
                     for name, dist in self.dispersions.items())

    def draws(self, case: int) -> dict[str, Any]:
        """The dispersed values of case `case`, each from its own stream."""
        return {name: dist.draw(np.random.default_rng(np.random.SeedSequence([self.seed, case, key])), base)
                for name, dist, key, base in self._streams}

    def case(self, values: dict[str, Any], controller: str) -> tuple[Scenario, AutopilotConfig]:
        """The scenario and autopilot of one case (raises ScenarioError for a drawn value the
        scenario refuses, e.g. a negative control effectiveness)."""
        data = dict(self._base_dict)  # _set copies each table it writes into
        template = self.autopilot_config(controller)
        gains, layout = template.pd_gains, template.fuzzy_layout
        for name, value in values.items():
            if name.startswith("autopilot.pd."):
                gains = replace(gains, **{name.removeprefix("autopilot.pd."): float(value)})
            elif name == "autopilot.fuzzy.error_scale":
                layout = replace(layout, error_centers_rad=tuple(c * value for c in layout.error_centers_rad))
            elif name == "autopilot.fuzzy.error_rate_scale":
                layout = replace(layout, error_rate_centers_rad_s=tuple(c * value
                                                                        for c in layout.error_rate_centers_rad_s))
            else:
                _set(data, name, value)
        scenario = scenario_from_dict(data, f"{self.source} case")
        return scenario, replace(template, pd_gains=gains, fuzzy_layout=layout)


# Frozen, so every case may start from the same ones (building them validates the layout).
_DEFAULT_GAINS, _DEFAULT_LAYOUT = PDGains(), MembershipLayout()


def _base_value(flat: dict[str, Any], name: str, gains: PDGains | None = None) -> Any:
    entry = _mode_entry(name)
    if entry:
        kind, channel, key, index = entry.groups()
        column = flat.get("vehicle", {}).get(kind, {}).get(channel, {}).get(key)
        return column[int(index)] if isinstance(column, list) and int(index) < len(column) else None
    if name.startswith("autopilot.pd."):  # the campaign's own gains ([autopilot.pd]), else the paper's
        return getattr(gains or PDGains(), name.removeprefix("autopilot.pd."))
    if name.startswith("autopilot.fuzzy."):
        return 1.0  # the scales multiply the default layout
    node: Any = flat
    for part in name.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _set(data: dict[str, Any], name: str, value: Any) -> None:
    """data[a][b]... = value for the dotted name, copying each table on the way (data's own
    tables may be shared with the base scenario's dict)."""
    entry = _mode_entry(name)
    if entry:  # one entry of a mode list: the tables and the list copied on the way
        kind, channel, key, index = entry.groups()
        vehicle = data["vehicle"] = dict(data.get("vehicle", {}))
        modes = vehicle[kind] = dict(vehicle.get(kind, {}))
        columns = modes[channel] = dict(modes.get(channel, {}))
        column = columns[key] = list(columns.get(key, []))
        column[int(index)] = value
        return
    parts = name.split(".")
    node = data
    for part in parts[:-1]:
        node[part] = dict(node.get(part, {}))
        node = node[part]
    node[parts[-1]] = value


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SpecError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _distribution(where: str, spec: Any, base: Any) -> Distribution:
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise SpecError(f"{where}: expected one of {{ {' | '.join(f'{d} = ...' for d in DISTRIBUTIONS)} }}, "
                        f"got {spec!r}")
    kind, p = next(iter(spec.items()))
    if kind in ("uniform", "integers"):
        if not isinstance(p, list) or len(p) != 2:
            raise SpecError(f"{where}: {kind} wants [low, high], got {p!r}")
        low, high = _number(where, p[0]), _number(where, p[1])
        if not low < high:
            raise SpecError(f"{where}: {kind} needs low < high, got [{p[0]}, {p[1]}]")
        return Distribution(kind, {"low": int(low) if kind == "integers" else low,
                                   "high": int(high) if kind == "integers" else high})
    if kind == "choice":
        if not isinstance(p, list) or not p:
            raise SpecError(f"{where}: choice wants a non-empty list of values, got {p!r}")
        return Distribution(kind, {"values": list(p)})
    if not isinstance(p, dict):
        raise SpecError(f"{where}: {kind} wants a table, got {p!r}")
    if kind == "normal":
        if set(p) == {"mean_pct", "sd_pct"}:
            if not isinstance(base, (int, float)) or isinstance(base, bool):
                raise SpecError(f"{where}: mean_pct/sd_pct need a numeric base value, the base has {base!r}")
            q = {k: _number(where, v) for k, v in p.items()}
        elif set(p) == {"mean", "sd"}:
            q = {k: _number(where, v) for k, v in p.items()}
        else:
            raise SpecError(f"{where}: normal wants {{ mean, sd }} or {{ mean_pct, sd_pct }}, got {sorted(p)}")
        if (q.get("sd", q.get("sd_pct"))) < 0:
            raise SpecError(f"{where}: a standard deviation cannot be negative")
        return Distribution(kind, q)
    if set(p) != {"mean", "sd", "low", "high"}:
        raise SpecError(f"{where}: truncnormal wants {{ mean, sd, low, high }}, got {sorted(p)}")
    q = {k: _number(where, v) for k, v in p.items()}
    if q["sd"] <= 0 or not q["low"] < q["high"]:
        raise SpecError(f"{where}: truncnormal needs sd > 0 and low < high")
    if not q["low"] - 6 * q["sd"] < q["mean"] < q["high"] + 6 * q["sd"]:
        raise SpecError(f"{where}: truncnormal mean {q['mean']} lies so far outside [low, high] that nothing "
                        "would be drawn")
    return Distribution(kind, q)


def _integer(source: str, key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SpecError(f"{source}: {key}: expected an integer >= {minimum}, got {value!r}")
    return value


def load_spec(path: str | Path, runs: int | None = None) -> CampaignSpec:
    path = Path(path)
    return parse_spec(read_config_text(path, "campaign", SpecError), str(path), path.parent, runs)


def parse_spec(text: str, source: str, base_dir: Path, runs: int | None = None,
               base: Scenario | None = None) -> CampaignSpec:
    """A spec from its text; `base` (a campaign's recorded base scenario) replaces the lookup."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    for key in data:
        if key not in TOP_KEYS:
            raise SpecError(f"{source}: {key}: unknown key (expected one of {', '.join(TOP_KEYS)})")
    scenario_name = data.get("scenario", "paper-coupled")
    if not isinstance(scenario_name, str):
        raise SpecError(f"{source}: scenario: expected a preset name or a path")
    if not scenario_name.endswith(".toml") or Path(scenario_name).is_absolute():
        ref = scenario_name
    else:
        ref = str(base_dir / scenario_name)
    if base is None:
        try:
            base = load_scenario(ref)
        except ScenarioError as exc:
            raise SpecError(f"{source}: scenario: {exc}") from None
    controllers = data.get("controllers", list(CONTROLLER_KINDS))
    if not isinstance(controllers, list) or not controllers or any(c not in CONTROLLER_KINDS for c in controllers):
        raise SpecError(f"{source}: controllers: expected a list of {', '.join(CONTROLLER_KINDS)}, got {controllers!r}")
    n = _integer(source, "runs", data.get("runs", 100) if runs is None else runs, 1)
    seed = _integer(source, "seed", data.get("seed", 0), 0)
    batch_size = _integer(source, "batch_size", data.get("batch_size", 1024), 1)
    allowed = dispersible_keys()
    flat = base.to_dict()
    autopilot = data.get("autopilot", {})
    if not isinstance(autopilot, dict):
        raise SpecError(f"{source}: autopilot: expected an [autopilot] table ([autopilot.pd], [autopilot.fuzzy], "
                        "[[autopilot.filters.<channel>]], as in the autopilot's own file)")
    try:
        gains = autopilot_config_from_data(autopilot, "pd", f"{source}: [autopilot]").pd_gains if autopilot else None
    except ConfigError as exc:
        raise SpecError(str(exc)) from None
    dispersions = {}
    table = data.get("dispersions", {})
    if not isinstance(table, dict):
        raise SpecError(f"{source}: dispersions: expected a table")
    for key, spec in table.items():
        where = f"{source}: [dispersions] {key}"
        entry = _mode_entry(key)
        if entry and _base_value(flat, key) is None:
            raise SpecError(f"{where}: the scenario has no such mode entry (vehicle.<bending|slosh>.<pitch|yaw>."
                            "<key>[index], the index within the scenario's list)")
        if key not in allowed and not entry:
            raise SpecError(f"{where}: not a dispersible key (a scenario key by its dotted name, e.g. "
                            "vehicle.ix_over_ic, autopilot.pd.kp, or one mode's entry, e.g. "
                            "vehicle.bending.pitch.frequency_rad_s[0])")
        dispersions[key] = _distribution(where, spec, _base_value(flat, key, gains))
    requirements = {}
    req_table = data.get("requirements", {})
    if not isinstance(req_table, dict):
        raise SpecError(f"{source}: requirements: expected a table")
    for metric, bound in req_table.items():
        where = f"{source}: [requirements] {metric}"
        if metric in STRUCTURE_METRICS and f"{metric.split('.')[0]}" not in {
                m.channel for m in base.structure.bending}:
            raise SpecError(f"{where}: the scenario has no bending mode in that channel")
        if metric not in METRICS and metric not in MARGIN_METRICS and metric not in STRUCTURE_METRICS:
            raise SpecError(f"{where}: unknown metric (expected <channel>.<metric> with channel pitch, yaw or roll "
                            f"and metric one of {', '.join(CASE_METRICS)}, gm_db, pm_deg, dm_ms, or swing.peak_rad)")
        if not isinstance(bound, dict) or not bound or set(bound) - {"max", "min"}:
            raise SpecError(f"{where}: expected {{ max = X }} and/or {{ min = X }}, got {bound!r}")
        req = Requirement(metric, *(None if bound.get(k) is None else _number(where, bound[k])
                                    for k in ("max", "min")))
        if req.max is not None and req.min is not None and req.min > req.max:
            raise SpecError(f"{where}: min {req.min} is above max {req.max}")
        requirements[metric] = req
    margins = data.get("margins", False)
    if not isinstance(margins, bool):
        raise SpecError(f"{source}: margins: expected true or false, got {margins!r}")
    margins = margins or any(k in MARGIN_METRICS for k in requirements)
    spec = CampaignSpec(str(data.get("name", Path(source).stem)), scenario_name, base, tuple(controllers), n, seed,
                        dispersions, requirements, batch_size, source, text, margins, autopilot)
    for controller in controllers:
        try:
            spec.autopilot_config(controller).filters.design(base.rate_hz)
        except (ConfigError, ValueError) as exc:
            raise SpecError(str(exc)) from None
    return spec
