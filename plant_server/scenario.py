"""Scenario files: TOML under `scenarios/`, loaded by name or path, strictly validated.

Every key has the paper's value as its default, so a file names only what it
changes. A bad file raises ScenarioError with one line naming the file and key.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from itertools import pairwise
from pathlib import Path
from typing import Any

from plant_server.actuator import SERVO_KINDS, ActuatorConfig
from plant_server.command_timing import CommandDelay
from plant_server.disturbance import AxisDisturbance, DisturbanceConfig
from plant_server.flex import MODE_CHANNELS, NO_STRUCTURE, BendingMode, SloshMode, Structure
from plant_server.plant import Plant
from plant_server.schedule import POSITIVE, SCHEDULED, CoefficientSchedule
from plant_server.sensors import ATTITUDE_SOURCES, SensorConfig
from plant_server.vehicle import CouplingConfig, VehicleModel, VehicleParams
from protocols.faults import Fault, FaultSpecError
from protocols.validate import guidance_problem
from rig_support.axes import CHANNELS


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line for the user."""


@dataclass(frozen=True)
class GuidanceCommand:
    """Reference angles, stepped at t = 0 (radians)."""

    pitch_rad: float = 1.0
    yaw_rad: float = 0.0
    roll_rad: float = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.pitch_rad, self.yaw_rad, self.roll_rad)


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    description: str = ""
    vehicle: VehicleParams = VehicleParams()
    coupling: CouplingConfig = CouplingConfig()
    command: GuidanceCommand = GuidanceCommand()
    duration_s: float = 3.0
    rate_hz: float = 1000.0
    physics_substeps: int = 1
    # When a command acts in lockstep, offline and in the batch engine (plant_server/command_timing.py).
    command_delay: CommandDelay = CommandDelay()
    # The terminal count before T-0 (docs/countdown.md); None: the mode's default.
    countdown_s: float | None = None
    # Link-layer faults of the plant's link (protocols/faults.py): ("rx:drop=0.1", ...).
    faults: tuple[str, ...] = ()
    fault_seed: int = 0
    # Realism (docs/realism.md), each off by default: servo dynamics and limits, sensors,
    # disturbances, a schedule. The actuator's position limit is the swing limit of every run,
    # the paper's ideal actuator's too (`swing_limit_rad`).
    actuator: ActuatorConfig = ActuatorConfig()
    sensors: SensorConfig = SensorConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    schedule: CoefficientSchedule | None = None
    # Bending modes and slosh ([vehicle.bending.<channel>], [vehicle.slosh.<channel>]).
    structure: Structure = NO_STRUCTURE
    source: str = field(default="<defaults>", compare=False)

    @property
    def model(self) -> VehicleModel:
        return VehicleModel(self.vehicle, self.coupling)

    @property
    def swing_limit_rad(self) -> float:
        return self.actuator.swing_limit_rad

    def with_swing_limit(self, limit_rad: float) -> Scenario:
        return replace(self, actuator=replace(self.actuator, swing_limit_rad=limit_rad))

    def check_transport(self, transport: str) -> None:
        """Refuse command angles the transport cannot carry as themselves (ScenarioError)."""
        problem = guidance_problem(transport, *self.command.as_tuple())
        if problem is not None:
            raise ScenarioError(f"{self.source}: [command] {problem[0]}: {problem[1]}")

    def plant(self) -> Plant:
        """A fresh plant core for this scenario (the offline simulator and the server use it)."""
        return Plant(self.model, self.rate_hz, self.actuator, self.physics_substeps, sensors=self.sensors,
                     disturbance=self.disturbance, schedule=self.schedule, structure=self.structure)

    @property
    def steps(self) -> int:
        return round(self.duration_s * self.rate_hz)

    def with_countdown(self, countdown_s: float, where: str = "--countdown-s") -> Scenario:
        """This scenario with another countdown (ScenarioError naming `where` if out of range)."""
        _check_value(where, "countdown", countdown_s)
        return replace(self, countdown_s=float(countdown_s))

    def countdown_periods(self, mode: str) -> int:
        """Periods flown before T-0 in `mode` ("realtime", "lockstep" or "offline")."""
        return countdown_periods(self.countdown_s, mode, self.rate_hz)

    def to_dict(self) -> dict[str, Any]:
        """The scenario as the TOML-shaped dict it was loaded from (for recordings)."""
        c = self.coupling
        return {
            "name": self.name,
            "description": self.description,
            "vehicle": {**{k: getattr(self.vehicle, k) for k in _FLOAT_KEYS["vehicle"]},
                        **({"schedule": {"time_s": list(self.schedule.time_s),
                                         "start_time_s": self.schedule.start_time_s,
                                         **{k: list(v) for k, v in self.schedule.values.items()},
                                         **{f"{kind}.{ch}.{name}[{i}]": list(v)
                                            for (kind, ch, i, name), v in self.schedule.mode_values.items()}}}
                           if self.schedule else {}),
                        **_structure_dict(self.structure)},
            "coupling": {
                "inertia": c.inertia,
                "kinematic": c.kinematic,
                "earth_rotation": c.earth_rotation,
                "launch_azimuth_deg": math.degrees(c.launch_azimuth_rad),
                "launch_latitude_deg": math.degrees(c.launch_latitude_rad),
            },
            "command": {"pitch_rad": self.command.pitch_rad, "yaw_rad": self.command.yaw_rad,
                        "roll_rad": self.command.roll_rad},
            "actuator": {k: v for k, v in vars(self.actuator).items() if v is not None},
            **({"sensors": {k: v for k, v in vars(self.sensors).items() if k != "enabled"}}
               if self.sensors.enabled else {}),
            "disturbance": {"seed": self.disturbance.seed, **{
                f"{axis}_{k}": v for axis in CHANNELS for k, v in vars(getattr(self.disturbance, axis)).items()
                if v != getattr(AxisDisturbance(), k)}},
            "run": {"duration_s": self.duration_s, "rate_hz": self.rate_hz,
                    "physics_substeps": self.physics_substeps,
                    **({"countdown_s": self.countdown_s} if self.countdown_s is not None else {}),
                    **({"command_delay_s": self.command_delay.delay_s,
                        "command_delay_jitter_s": self.command_delay.jitter_s,
                        "command_delay_seed": self.command_delay.seed} if self.command_delay.active else {})},
            "faults": {"specs": list(self.faults), "seed": self.fault_seed},
        }


# Schema: section -> key -> constraint. "pos" > 0, "nonneg" >= 0, "any" finite,
# "lat" within +/-90, "bool", "int_pos" integer >= 1.
_FLOAT_KEYS: dict[str, dict[str, str]] = {
    "vehicle": {
        "pitch_stiffness_per_s2": "any",
        "pitch_damping_per_s": "any",
        "pitch_control_per_s2": "pos",
        "roll_damping_per_s": "any",
        "roll_control_per_s2": "pos",
        "ix_over_ic": "nonneg",
    },
}
_SCHEMA: dict[str, dict[str, str]] = {
    **_FLOAT_KEYS,
    "coupling": {
        "inertia": "bool",
        "kinematic": "bool",
        "earth_rotation": "bool",
        "launch_azimuth_deg": "any",
        "launch_latitude_deg": "lat",
    },
    "command": {"pitch_rad": "any", "yaw_rad": "any", "roll_rad": "any"},
    "actuator": {"swing_limit_rad": "pos", "servo": "servo_kind", "servo_time_constant_s": "pos",
                 "servo_natural_frequency_rad_s": "pos", "servo_damping_ratio": "pos", "rate_limit_rad_s": "pos",
                 "dead_band_rad": "nonneg", "delay_periods": "int_nonneg"},
    "sensors": {"seed": "int", "gyro_noise_density_rad_s_per_rthz": "nonneg", "gyro_bias_rad_s": "any",
                "gyro_bias_walk_rad_s_per_rts": "nonneg", "rate_quantization_rad_s": "nonneg",
                "attitude": "attitude_kind", "attitude_noise_rad": "nonneg", "delay_periods": "int_nonneg"},
    "disturbance": {"seed": "int", **{f"{axis}_{key}": kind for axis in CHANNELS for key, kind in (
        ("step_rad_s2", "any"), ("step_time_s", "nonneg"), ("ramp_rad_s3", "any"), ("ramp_start_s", "nonneg"),
        ("gust_amplitude_rad_s2", "any"), ("gust_start_s", "nonneg"), ("gust_duration_s", "nonneg"),
        ("turbulence_rms_rad_s2", "nonneg"), ("turbulence_time_constant_s", "pos"))}},
    "run": {"duration_s": "pos", "rate_hz": "pos", "physics_substeps": "int_pos", "command_delay_s": "nonneg",
            "command_delay_jitter_s": "nonneg", "command_delay_seed": "int", "countdown_s": "countdown"},
    "faults": {"specs": "fault_list", "seed": "int"},
}
_TOP_LEVEL_STRINGS = ("name", "description")

PRESET_PACKAGE = "scenarios"


# Realtime runs start on a warm loop: a second of exchanges before T-0 (docs/countdown.md).
DEFAULT_REALTIME_COUNTDOWN_S = 1.0
MAX_COUNTDOWN_S = 600.0  # a terminal count of ten minutes is a scenario, longer is a typo


def countdown_periods(countdown_s: float | None, mode: str, rate_hz: float) -> int:
    """Countdown periods: at least countdown_s, rounded up so T-0 falls on a whole millisecond
    of the wire's time (MAVLink carries a guidance's start time in milliseconds)."""
    if countdown_s is None:
        countdown_s = DEFAULT_REALTIME_COUNTDOWN_S if mode == "realtime" else 0.0
    n = math.ceil(countdown_s * rate_hz - 1e-9)
    if n <= 0:
        return 0
    for periods in range(n, n + 1001):
        if round(periods * 1e6 / rate_hz) % 1000 == 0:
            return periods
    raise ScenarioError(f"[run] countdown_s: no countdown near {countdown_s:g} s ends on a whole millisecond "
                        f"at {rate_hz:g} Hz")


def _check_value(where: str, kind: str, value: Any) -> Any:
    if kind == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind == "fault_list":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ScenarioError(f"{where}: expected a list of fault specs like [\"rx:drop=0.1\"], got {value!r}")
        try:
            for spec in value:
                Fault.parse(spec)
        except FaultSpecError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
        return tuple(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: expected an integer, got {value!r}")
        return value
    if kind in ("servo_kind", "attitude_kind"):
        allowed = SERVO_KINDS if kind == "servo_kind" else ATTITUDE_SOURCES
        if value not in allowed:
            raise ScenarioError(f"{where}: expected one of {', '.join(allowed)}, got {value!r}")
        return value
    if kind == "int_nonneg":
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ScenarioError(f"{where}: expected an integer >= 0, got {value!r}")
        return value
    if kind == "int_pos":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: expected an integer, got {value!r}")
        if value < 1:
            raise ScenarioError(f"{where}: must be at least 1, got {value}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{where}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(f"{where}: must be finite, got {value}")
    if kind == "countdown" and not 0.0 <= value <= MAX_COUNTDOWN_S:
        raise ScenarioError(f"{where}: must be within [0, {MAX_COUNTDOWN_S:g}] s, got {value:g}")
    if kind == "pos" and value <= 0.0:
        raise ScenarioError(f"{where}: must be positive, got {value}")
    if kind == "nonneg" and value < 0.0:
        raise ScenarioError(f"{where}: must not be negative, got {value}")
    if kind == "lat" and abs(value) > 90.0:
        raise ScenarioError(f"{where}: latitude must be within [-90, 90] degrees, got {value}")
    return value


def _validated(data: dict[str, Any], source: str) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for key, value in data.items():
        if key in _TOP_LEVEL_STRINGS:
            if not isinstance(value, str):
                raise ScenarioError(f"{source}: {key}: expected a string, got {value!r}")
            continue
        if key not in _SCHEMA:
            known = ", ".join([*_TOP_LEVEL_STRINGS, *(f"[{s}]" for s in _SCHEMA)])
            raise ScenarioError(f"{source}: {key}: unknown key (expected one of {known})")
        if not isinstance(value, dict):
            raise ScenarioError(f"{source}: {key}: expected a [{key}] table, got {value!r}")
        section = {}
        for sub, subvalue in value.items():
            where = f"{source}: [{key}] {sub}"
            if key == "vehicle" and sub == "schedule":
                section[sub] = _schedule(f"{source}: [vehicle.schedule]", subvalue)
                continue
            if key == "vehicle" and sub in _MODE_KEYS:
                section[sub] = _modes(f"{source}: [vehicle.{sub}", sub, subvalue)
                continue
            if sub not in _SCHEMA[key]:
                raise ScenarioError(f"{where}: unknown key (expected one of {', '.join(_SCHEMA[key])})")
            section[sub] = _check_value(where, _SCHEMA[key][sub], subvalue)
        out[key] = section
    return out


def _schedule(where: str, table: Any) -> CoefficientSchedule:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table of equal-length lists")
    times = table.get("time_s")
    if not isinstance(times, list) or not times:
        raise ScenarioError(f"{where} time_s: expected a non-empty list of flight times")
    times_f = [_check_value(f"{where} time_s", "any", t) for t in times]
    if any(b <= a for a, b in pairwise(times_f)):
        raise ScenarioError(f"{where} time_s: times must be strictly increasing, got {times}")
    values = {}
    mode_values = {}
    for key, column in table.items():
        if key in ("time_s", "start_time_s"):
            continue
        entry = MODE_ENTRY.match(key)
        if key not in SCHEDULED and not (entry and entry.group(3) in _MODE_KEYS[entry.group(1)]):
            raise ScenarioError(f"{where} {key}: not a scheduled coefficient (expected one of {', '.join(SCHEDULED)}, "
                                "or a mode's entry such as \"bending.pitch.frequency_rad_s[0]\")")
        if not isinstance(column, list) or len(column) != len(times):
            raise ScenarioError(f"{where} {key}: expected a list of {len(times)} numbers, one per time_s")
        if entry:
            kind, channel, name, index = entry.groups()
            check = _MODE_KEYS[kind][name][0]
            mode_values[(kind, channel, int(index), name)] = tuple(
                _check_value(f"{where} {key}", check, v) for v in column)
            continue
        col = [_check_value(f"{where} {key}", "pos" if key in POSITIVE else "any", v) for v in column]
        values[key] = tuple(col)
    start = _check_value(f"{where} start_time_s", "any", table.get("start_time_s", times_f[0]))
    if not times_f[0] <= start <= times_f[-1]:
        raise ScenarioError(f"{where} start_time_s: {start} is off the table [{times_f[0]}, {times_f[-1]}]")
    return CoefficientSchedule(tuple(times_f), values, start, mode_values)


# One entry of a mode list, as [vehicle.schedule] and campaigns name it: "bending.pitch.frequency_rad_s[0]".
MODE_ENTRY = re.compile(rf"^(bending|slosh)\.({'|'.join(MODE_CHANNELS)})\.([a-z_0-9]+)\[(\d+)\]$")
# Per mode kind: its keys, the check of each, and the dataclass field each fills.
_MODE_KEYS: dict[str, dict[str, tuple[str, str]]] = {
    "bending": {"frequency_rad_s": ("pos", "frequency_rad_s"), "damping_ratio": ("nonneg", "damping_ratio"),
                "modal_gain_per_s2": ("any", "modal_gain_per_s2"), "slope_at_sensor": ("any", "slope_at_sensor")},
    "slosh": {"frequency_rad_s": ("pos", "frequency_rad_s"), "damping_ratio": ("nonneg", "damping_ratio"),
              "mass_ratio": ("nonneg", "mass_ratio")},
}


def _modes(where: str, kind: str, table: Any) -> tuple[BendingMode, ...] | tuple[SloshMode, ...]:
    """[vehicle.bending.<channel>] / [vehicle.slosh.<channel>]: equal-length lists, one entry per mode."""
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}]: expected tables per channel ({', '.join(MODE_CHANNELS)})")
    keys = _MODE_KEYS[kind]
    modes: list[Any] = []
    for channel, columns in table.items():
        at = f"{where}.{channel}]"
        if channel not in MODE_CHANNELS:
            raise ScenarioError(f"{at}: unknown channel (expected one of {', '.join(MODE_CHANNELS)}; "
                                "roll torsion is not modelled)")
        if not isinstance(columns, dict):
            raise ScenarioError(f"{at}: expected a table of equal-length lists")
        for key in columns:
            if key not in keys:
                raise ScenarioError(f"{at} {key}: unknown key (expected one of {', '.join(keys)})")
        missing = [k for k in keys if k not in columns]
        if missing:
            raise ScenarioError(f"{at} {missing[0]}: missing (each mode needs {', '.join(keys)})")
        lengths = {k: len(v) if isinstance(v, list) else None for k, v in columns.items()}
        n = lengths["frequency_rad_s"]
        for key, length in lengths.items():
            if length is None or length != n or n == 0:
                raise ScenarioError(f"{at} {key}: expected a list of {n or 'one or more'} numbers, one per mode "
                                    f"(as frequency_rad_s), got {columns[key]!r}")
        checked = {k: [_check_value(f"{at} {k}", keys[k][0], v) for v in columns[k]] for k in keys}
        cls = BendingMode if kind == "bending" else SloshMode
        for i in range(n):
            modes.append(cls(channel=channel, **{keys[k][1]: checked[k][i] for k in keys}))
    return tuple(modes)


def _structure_dict(structure: Structure) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind, modes in (("bending", structure.bending), ("slosh", structure.slosh)):
        by_channel: dict[str, dict[str, list[float]]] = {}
        for m in modes:
            columns = by_channel.setdefault(m.channel, {k: [] for k in _MODE_KEYS[kind]})
            for key, (_, attr) in _MODE_KEYS[kind].items():
                columns[key].append(getattr(m, attr))
        if by_channel:
            out[kind] = by_channel
    return out


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    """Build a Scenario from a TOML-shaped dict, validating every key."""
    s = _validated(data, source)
    base = Scenario()
    coupling_in = dict(s.get("coupling", {}))
    coupling = base.coupling
    if "launch_azimuth_deg" in coupling_in:
        coupling = replace(coupling, launch_azimuth_rad=math.radians(coupling_in.pop("launch_azimuth_deg")))
    if "launch_latitude_deg" in coupling_in:
        coupling = replace(coupling, launch_latitude_rad=math.radians(coupling_in.pop("launch_latitude_deg")))
    coupling = replace(coupling, **coupling_in)
    run = s.get("run", {})
    vehicle = dict(s.get("vehicle", {}))
    schedule = vehicle.pop("schedule", None)
    structure = Structure(vehicle.pop("bending", ()), vehicle.pop("slosh", ()))  # type: ignore[arg-type]
    for kind, channel, index, name in (schedule.mode_values if schedule else {}):
        if structure.row_of(kind, channel, index) is None:
            raise ScenarioError(f"{source}: [vehicle.schedule] {kind}.{channel}.{name}[{index}]: the scenario has no "
                                f"{kind} mode {index} in {channel} ([vehicle.{kind}.{channel}] lists them)")
    actuator = s.get("actuator", {})
    dist = s.get("disturbance", {})
    axes = {axis: AxisDisturbance(**{k[len(axis) + 1:]: v for k, v in dist.items() if k.startswith(axis + "_")})
            for axis in CHANNELS}
    duration_s = run.get("duration_s", base.duration_s)
    delay = CommandDelay(run.get("command_delay_s", 0.0), run.get("command_delay_jitter_s", 0.0),
                         run.get("command_delay_seed", 0))
    problem = delay.problem(duration_s)
    if problem is not None:
        raise ScenarioError(f"{source}: [run] {problem[0]}: {problem[1]}")
    return Scenario(
        name=data.get("name", Path(source).stem if source.endswith(".toml") else base.name),
        description=data.get("description", ""),
        vehicle=replace(base.vehicle, **vehicle),
        actuator=replace(base.actuator, **actuator),
        sensors=SensorConfig(enabled=True, **s["sensors"]) if "sensors" in s else base.sensors,
        disturbance=DisturbanceConfig(seed=dist.get("seed", 0), **axes),
        schedule=schedule,
        structure=structure,
        coupling=coupling,
        command=replace(base.command, **s.get("command", {})),
        duration_s=duration_s,
        command_delay=delay,
        countdown_s=run.get("countdown_s", base.countdown_s),
        rate_hz=run.get("rate_hz", base.rate_hz),
        physics_substeps=run.get("physics_substeps", base.physics_substeps),
        faults=s.get("faults", {}).get("specs", base.faults),
        fault_seed=s.get("faults", {}).get("seed", base.fault_seed),
        source=source,
    )


def _toml_key(key: str) -> str:
    """A bare key, or quoted where TOML needs it (a scheduled mode's "bending.pitch.w[0]")."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def to_toml(data: dict[str, Any]) -> str:
    """A scenario dict (Scenario.to_dict()) as a TOML file that load_scenario reads back."""
    value = _toml_value
    lines = [f"{k} = {value(data[k])}" for k in _TOP_LEVEL_STRINGS if k in data]
    for section, table in data.items():
        if not isinstance(table, dict) or not table:
            continue
        nested = {k: v for k, v in table.items() if isinstance(v, dict)}
        lines += ["", f"[{section}]"] + [f"{k} = {value(v)}" for k, v in table.items() if not isinstance(v, dict)]
        lines += _nested_tables(section, nested)
    return "\n".join(lines) + "\n"


def _nested_tables(prefix: str, tables: dict[str, Any]) -> list[str]:
    lines: list[str] = []
    for name, sub in tables.items():
        deeper = {k: v for k, v in sub.items() if isinstance(v, dict)}
        plain = {k: v for k, v in sub.items() if not isinstance(v, dict)}
        if plain:
            lines += ["", f"[{prefix}.{name}]"] + [
                f"{_toml_key(k)} = {_toml_value(v)}" for k, v in plain.items()]
        lines += _nested_tables(f"{prefix}.{name}", deeper)
    return lines


def preset_names() -> list[str]:
    root = resources.files(PRESET_PACKAGE)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def read_config_text(path: Path, kind: str, error: type[Exception]) -> str:
    """A scenario or campaign file's text; `error` with the file's name and the reason if it
    cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such {kind} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None


def load_scenario(name_or_path: str) -> Scenario:
    """Load a preset by name (e.g. "paper-coupled") or a TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists() or "/" in name_or_path:
        source = str(path)
        text = read_config_text(path, "scenario", ScenarioError)
    else:
        preset = resources.files(PRESET_PACKAGE) / f"{name_or_path}.toml"
        source = f"{name_or_path} (preset)"
        if not preset.is_file():
            raise ScenarioError(
                f"{name_or_path}: no such preset scenario (presets: {', '.join(preset_names())}; or give a path)"
            )
        text = preset.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return scenario_from_dict(data, source)
