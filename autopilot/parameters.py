"""The autopilot's tunable numbers as named float parameters: what a ground station reads and sets
over the MAVLink parameter protocol, and what the C build (examples/c-autopilot) is configured by.

Names follow MAVLink's rule (at most 16 characters) and this table, in this order:

    PD_KP, PD_KD, PD_TAU, PD_ON_MEAS          the PD's gains, derivative filter, derivative on
                                              measurement (0 or 1)
    FZ_E_SCALE, FZ_DE_SCALE                   the fuzzy layout's scale (x the centres below)
    FZ_E0 .. FZ_E6, FZ_DE0 .. FZ_DE6          the fuzzy layout's set centres
    F<c><n>_KIND                              structural filter section n (1-9) of channel c (P
                                              pitch, Y yaw, R roll): its kind, read only
    F<c><n>_FREQ, _DEPTH, _WIDTH, _DAMP,      its numbers (those its kind has; raw: B0-B2, A0-A2)
    _ZERO, _POLE, _B0 .. _A2

A value is refused when it is not finite, outside the parameter's [minimum, maximum], or gives a
configuration the autopilot cannot fly (fuzzy centres not increasing, a filter section that
cannot be designed at the plant's rate): `ParameterError`, and nothing changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from autopilot.attitude import AutopilotConfig
from autopilot.filters import FILTER_KINDS, FilterError, FilterSection
from autopilot.fuzzy import MembershipLayout
from autopilot.pd import PDGains
from rig_support.axes import CHANNELS

NAME_MAX_CHARS = 16  # PARAM_VALUE.param_id
MAX_SECTIONS = 9
CHANNEL_LETTERS = ("P", "Y", "R")  # CHANNELS' order
FILTER_KIND_NUMBERS = {kind: i + 1 for i, kind in enumerate(FILTER_KINDS)}
# Section numbers per kind: (suffix, FilterSection field, index in a raw tuple or None).
SECTION_NUMBERS = {
    "notch": (("FREQ", "frequency_rad_s"), ("DEPTH", "depth_db"), ("WIDTH", "width")),
    "low_pass": (("FREQ", "frequency_rad_s"), ("DAMP", "damping_ratio")),
    "lead_lag": (("ZERO", "zero_rad_s"), ("POLE", "pole_rad_s")),
    "all_pass": (("FREQ", "frequency_rad_s"), ("DAMP", "damping_ratio")),
    "raw": (("B0", "b"), ("B1", "b"), ("B2", "b"), ("A0", "a"), ("A1", "a"), ("A2", "a")),
}
# Bounds a value must lie in: wide enough for any vehicle, narrow enough to refuse a typo.
BOUNDS = {"PD_KP": (0.0, 1e3), "PD_KD": (0.0, 1e2), "PD_TAU": (0.0, 10.0), "PD_ON_MEAS": (0.0, 1.0),
          "FZ_E_SCALE": (1e-3, 1e3), "FZ_DE_SCALE": (1e-3, 1e3), "FZ_E": (-1e3, 1e3), "FZ_DE": (-1e5, 1e5),
          "KIND": (1.0, float(len(FILTER_KINDS))), "FREQ": (0.0, 1e6), "DEPTH": (0.0, 200.0), "WIDTH": (0.0, 10.0),
          "DAMP": (0.0, 10.0), "ZERO": (0.0, 1e6), "POLE": (0.0, 1e6), "B": (-1e6, 1e6), "A": (-1e6, 1e6)}


class ParameterError(ValueError):
    """A value refused (one line: the name, the value and why)."""


@dataclass(frozen=True)
class Parameter:
    name: str
    value: float
    minimum: float
    maximum: float
    read_only: bool = False


def _bounds(name: str) -> tuple[float, float]:
    if name in BOUNDS:
        return BOUNDS[name]
    if name.startswith("FZ_"):
        return BOUNDS[name.rstrip("0123456789")]
    suffix = name.split("_", 1)[1]
    return BOUNDS[suffix.rstrip("012")]


def _section_values(section: FilterSection) -> list[tuple[str, float]]:
    out = [("KIND", float(FILTER_KIND_NUMBERS[section.kind]))]
    for i, (suffix, field) in enumerate(SECTION_NUMBERS[section.kind]):
        value = getattr(section, field)
        out.append((suffix, float(value[i % 3]) if isinstance(value, tuple) else float(value)))
    return out


class ParameterSet:
    """The parameters of one autopilot configuration, in protocol order, and the configuration
    each change gives. The fuzzy scales multiply the centres they were set with."""

    def __init__(self, config: AutopilotConfig) -> None:
        for name in CHANNELS:
            if len(config.filters.sections(CHANNELS.index(name))) > MAX_SECTIONS:
                raise ParameterError(f"[[filters.{name}]]: at most {MAX_SECTIONS} sections have parameters")
        self.config = config
        g, lay = config.pd_gains, config.fuzzy_layout
        values: list[tuple[str, float]] = [("PD_KP", g.kp), ("PD_KD", g.kd_s), ("PD_TAU", g.derivative_filter_tau_s),
                                           ("PD_ON_MEAS", 1.0 if g.derivative_on_measurement else 0.0),
                                           ("FZ_E_SCALE", 1.0), ("FZ_DE_SCALE", 1.0)]
        values += [(f"FZ_E{i}", c) for i, c in enumerate(lay.error_centers_rad)]
        values += [(f"FZ_DE{i}", c) for i, c in enumerate(lay.error_rate_centers_rad_s)]
        for ci, letter in enumerate(CHANNEL_LETTERS):
            for j, section in enumerate(config.filters.sections(ci)):
                values += [(f"F{letter}{j + 1}_{suffix}", v) for suffix, v in _section_values(section)]
        self.names = [n for n, _ in values]
        self.values = {n: float(v) for n, v in values}

    def table(self) -> list[Parameter]:
        return [Parameter(n, self.values[n], *_bounds(n), read_only=n.endswith("_KIND")) for n in self.names]

    def index(self, name: str) -> int | None:
        return self.names.index(name) if name in self.values else None

    def derived(self, values: dict[str, float]) -> AutopilotConfig:
        """The configuration these values give (ParameterError if it cannot be flown)."""
        v = values
        gains = PDGains(v["PD_KP"], v["PD_KD"], v["PD_TAU"], v["PD_ON_MEAS"] == 1.0)
        try:
            layout = MembershipLayout(tuple(v[f"FZ_E{i}"] * v["FZ_E_SCALE"] for i in range(7)),
                                      tuple(v[f"FZ_DE{i}"] * v["FZ_DE_SCALE"] for i in range(7)))
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        channels = {}
        for ci, (letter, channel) in enumerate(zip(CHANNEL_LETTERS, CHANNELS, strict=True)):
            sections = []
            for j, section in enumerate(self.config.filters.sections(ci)):
                prefix = f"F{letter}{j + 1}_"
                numbers = SECTION_NUMBERS[section.kind]
                if section.kind == "raw":
                    sections.append(replace(section, b=tuple(v[prefix + f"B{i}"] for i in range(3)),
                                            a=tuple(v[prefix + f"A{i}"] for i in range(3))))
                else:
                    sections.append(replace(section, **{field: v[prefix + suffix] for suffix, field in numbers}))
            channels[channel] = tuple(sections)
        return replace(self.config, pd_gains=gains, fuzzy_layout=layout,
                       filters=replace(self.config.filters, **channels))

    def set(self, name: str, value: float, rate_hz: float | None = None) -> AutopilotConfig:
        """Set one parameter and return the configuration it gives; ParameterError (and nothing
        changed) if refused. Filters are checked at `rate_hz` (default: their design rate)."""
        if name not in self.values:
            raise ParameterError(f"{name}: no such parameter")
        lo, hi = _bounds(name)
        if name.endswith("_KIND"):
            raise ParameterError(f"{name}: read only (a section's kind is set by the configuration file)")
        if not math.isfinite(value):
            raise ParameterError(f"{name}: {value!r} is not a number")
        if not lo <= value <= hi:
            raise ParameterError(f"{name}: {value:g} is outside [{lo:g}, {hi:g}]")
        if name == "PD_ON_MEAS" and value not in (0.0, 1.0):
            raise ParameterError(f"{name}: {value:g} must be 0 or 1")
        trial = dict(self.values)
        trial[name] = float(value)
        config = self.derived(trial)
        try:
            config.filters.design(rate_hz)
        except FilterError as exc:
            raise ParameterError(f"{name}: {exc}") from None
        self.values = trial
        return config


def params_text(config: AutopilotConfig) -> str:
    """The parameters as `NAME VALUE` lines (the C build's --params file), values exact."""
    table = ParameterSet(config).table()
    lines = ["# autopilot parameters (autopilot/parameters.py): NAME VALUE, float64 exact"]
    lines += [f"{p.name} {p.value!r}" for p in table]
    return "\n".join(lines) + "\n"
