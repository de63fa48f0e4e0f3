"""The autopilot's own configuration file (TOML): gains and fuzzy layout, nothing else.

    [pd]
    kp = 5.84
    kd_s = 0.351
    derivative_filter_tau_s = 0.0
    derivative_on_measurement = false
    [fuzzy]
    error_centers_rad = [-0.5, -0.25, -0.125, 0.0, 0.125, 0.25, 0.5]
    error_rate_centers_rad_s = [-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0]

Every key defaults to the paper's value. The scenario stays with the plant.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

from autopilot.attitude import AutopilotConfig
from autopilot.fuzzy import MembershipLayout
from autopilot.pd import PDGains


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
    for key in data:
        if key not in ("pd", "fuzzy"):
            raise ConfigError(f"{path}: {key}: unknown key (expected [pd] or [fuzzy])")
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
    try:
        return AutopilotConfig(controller, PDGains(**pd_kwargs), MembershipLayout(**fz_kwargs))
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None
