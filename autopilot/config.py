"""The autopilot's own configuration file (TOML): gains and fuzzy layout, nothing else.

    [pd]
    kp = 5.84
    kd_s = 0.351
    derivative_filter_tau_s = 0.0
    derivative_on_measurement = false
    [fuzzy]
    error_centers_rad = [-0.5, -0.25, -0.125, 0.0, 0.125, 0.25, 0.5]
    error_rate_centers_rad_s = [-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0]
    [filters]
    rate_hz = 1000.0            # the rate designed for (the plant's announced rate wins)
    [[filters.pitch]]           # sections in order, per channel (pitch, yaw, roll)
    kind = "notch"              # notch, low_pass, lead_lag, all_pass or raw (autopilot/filters.py)
    frequency_rad_s = 70.0
    depth_db = 20.0
    width = 0.5

Every key defaults to the paper's value (no filters). The scenario stays with the plant.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

from autopilot.attitude import AutopilotConfig
from autopilot.filters import FilterConfig, FilterError, FilterSection
from autopilot.fuzzy import MembershipLayout
from autopilot.pd import PDGains
from rig_support.axes import CHANNELS


class ConfigError(ValueError):
    pass


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _section(source: str, data: dict[str, Any], name: str, allowed: set[str]) -> dict[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: {name}: expected a [{name}] table")
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{source}: [{name}] {key}: unknown key (expected one of {', '.join(sorted(allowed))})")
    return table


def load_autopilot_config(path: str | None, controller: str) -> AutopilotConfig:
    if path is None:
        return AutopilotConfig(controller)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    return autopilot_config_from_text(text, controller, path)


def autopilot_config_from_text(text: str, controller: str, path: str) -> AutopilotConfig:
    """The configuration a file's text gives (`path` names it in errors)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    return autopilot_config_from_data(data, controller, path)


def autopilot_config_from_data(data: dict[str, Any], controller: str, path: str) -> AutopilotConfig:
    """The configuration of a file's tables ([pd], [fuzzy], [filters]; a campaign's [autopilot])."""
    for key in data:
        if key not in ("pd", "fuzzy", "filters"):
            raise ConfigError(f"{path}: {key}: unknown key (expected [pd], [fuzzy] or [filters])")
    pd_in = _section(path, data, "pd", {f.name for f in fields(PDGains)})
    pd_kwargs: dict[str, Any] = {}
    for key, value in pd_in.items():
        if key == "derivative_on_measurement":
            if not isinstance(value, bool):
                raise ConfigError(f"{path}: [pd] {key}: expected true or false")
            pd_kwargs[key] = value
        else:
            pd_kwargs[key] = _number(f"{path}: [pd] {key}", value)
    fz_in = _section(path, data, "fuzzy", {"error_centers_rad", "error_rate_centers_rad_s"})
    fz_kwargs = {}
    for key, value in fz_in.items():
        if not isinstance(value, list):
            raise ConfigError(f"{path}: [fuzzy] {key}: expected a list of 7 numbers")
        fz_kwargs[key] = tuple(_number(f"{path}: [fuzzy] {key}", v) for v in value)
    filters = _filters(path, data.get("filters", {}))
    try:
        return AutopilotConfig(controller, PDGains(**pd_kwargs), MembershipLayout(**fz_kwargs), filters)
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None


_SECTION_NUMBERS = ("frequency_rad_s", "depth_db", "width", "damping_ratio", "zero_rad_s", "pole_rad_s")
_SECTION_KEYS = {"notch": ("frequency_rad_s", "depth_db", "width"), "low_pass": ("frequency_rad_s", "damping_ratio"),
                 "lead_lag": ("zero_rad_s", "pole_rad_s"), "all_pass": ("frequency_rad_s", "damping_ratio"),
                 "raw": ("b", "a")}


def _filters(path: str, table: Any) -> FilterConfig:
    """[filters] rate_hz and [[filters.<channel>]] sections, each designed once here so a
    section that cannot be is refused at start-up."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: filters: expected a [filters] table")
    for key in table:
        if key not in ("rate_hz", *CHANNELS):
            raise ConfigError(f"{path}: [filters] {key}: unknown key (expected rate_hz, "
                              f"{', '.join(f'[[filters.{c}]]' for c in CHANNELS)})")
    rate_hz = _number(f"{path}: [filters] rate_hz", table.get("rate_hz", FilterConfig.rate_hz))
    if rate_hz <= 0.0:
        raise ConfigError(f"{path}: [filters] rate_hz: must be positive, got {rate_hz:g}")
    channels: dict[str, tuple[FilterSection, ...]] = {}
    for channel in CHANNELS:
        entries = table.get(channel, [])
        if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
            raise ConfigError(f"{path}: [filters] {channel}: expected [[filters.{channel}]] sections")
        sections = []
        for j, entry in enumerate(entries):
            where = f"{path}: [[filters.{channel}]] section {j + 1}:"
            kind = entry.get("kind")
            if kind not in _SECTION_KEYS:
                raise ConfigError(f"{where} kind: expected one of {', '.join(_SECTION_KEYS)}, got {kind!r}")
            allowed = ("kind", *_SECTION_KEYS[kind])
            for key in entry:
                if key not in allowed:
                    raise ConfigError(f"{where} {key}: not a key of a {kind} section (expected {', '.join(allowed)})")
            for key in _SECTION_KEYS[kind]:
                if key not in entry:
                    raise ConfigError(f"{where} {key}: missing (a {kind} section needs {', '.join(allowed[1:])})")
            kwargs: dict[str, Any] = {}
            for key in _SECTION_KEYS[kind]:
                if key in _SECTION_NUMBERS:
                    kwargs[key] = _number(f"{where} {key}", entry[key])
                else:
                    value = entry[key]
                    if not isinstance(value, list) or len(value) != 3:
                        raise ConfigError(f"{where} {key}: expected a list of 3 numbers")
                    kwargs[key] = tuple(_number(f"{where} {key}", v) for v in value)
            sections.append(FilterSection(kind, **kwargs))
        channels[channel] = tuple(sections)
    config = FilterConfig(**channels, rate_hz=rate_hz)
    try:
        config.design()
    except FilterError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return config


def autopilot_config_toml(config: AutopilotConfig) -> str:
    """The configuration as the file autopilot_config_from_text reads back (a campaign case's
    autopilot for a two-process re-flight)."""
    g, lay, f = config.pd_gains, config.fuzzy_layout, config.filters

    def number_list(values: tuple[float, ...]) -> str:
        return "[" + ", ".join(repr(float(v)) for v in values) + "]"

    lines = ["[pd]", f"kp = {g.kp!r}", f"kd_s = {g.kd_s!r}", f"derivative_filter_tau_s = {g.derivative_filter_tau_s!r}",
             f"derivative_on_measurement = {'true' if g.derivative_on_measurement else 'false'}", "", "[fuzzy]",
             f"error_centers_rad = {number_list(lay.error_centers_rad)}",
             f"error_rate_centers_rad_s = {number_list(lay.error_rate_centers_rad_s)}", "", "[filters]",
             f"rate_hz = {f.rate_hz!r}"]
    for channel in CHANNELS:
        for section in getattr(f, channel):
            lines += ["", f"[[filters.{channel}]]", f'kind = "{section.kind}"']
            for key in _SECTION_KEYS[section.kind]:
                value = getattr(section, key)
                lines.append(f"{key} = {number_list(value) if isinstance(value, tuple) else repr(float(value))}")
    return "\n".join(lines) + "\n"
