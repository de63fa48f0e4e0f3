"""Swing-angle (fin / gimbal) actuators: the paper's ideal limiter and servo dynamics.

Ideal (the paper, default): the commanded swing is the nozzle angle at once, clipped
to the position limit. A servo (`first_order`, `second_order`) follows the command
with its own dynamics, one per channel (pitch, yaw, roll), all with the same settings:

  first order   d(delta)/dt = clip((delta_cmd - delta) / tau, -rate_limit, +rate_limit)
  second order  d(delta)/dt = clip(v, -rate_limit, +rate_limit)
                dv/dt = wn^2 (delta_cmd - delta) - 2 zeta wn v,   v held within +/-rate_limit

The position limit clips the achieved deflection (the servo stops at it); a dead band
ignores command errors smaller than it; a transport delay applies each command that
many periods late (zero before). Servo states are integrated with the vehicle
(plant_server/period.py), so the nozzle moves within the period. The servo laws are
@kernel functions over tuples, shared by the plant and the batch engine.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from plant_server.vehicle import Command
from rig_support.axes import CHANNELS
from rig_support.jit import kernel
from rig_support.swing import CLIPPED, HELD, clip, guarded

SERVO_KINDS = ("ideal", "first_order", "second_order")
# The kernels' servo kind is its index in SERVO_KINDS (numba folds these into constants).
IDEAL, SECOND_ORDER = SERVO_KINDS.index("ideal"), SERVO_KINDS.index("second_order")


@dataclass(frozen=True)
class ActuatorConfig:
    # The paper's linear model has no actuator limit; this one is large enough not to clip
    # the discrete PD's derivative kick at 1 kHz (~357 rad).
    swing_limit_rad: float = 400.0
    servo: str = "ideal"
    servo_time_constant_s: float = 0.01
    servo_natural_frequency_rad_s: float = 70.0
    servo_damping_ratio: float = 0.7
    rate_limit_rad_s: float | None = None  # None: no rate limit
    dead_band_rad: float = 0.0
    delay_periods: int = 0

    def __post_init__(self) -> None:
        if self.servo not in SERVO_KINDS:
            raise ValueError(f"servo must be one of {SERVO_KINDS}, got {self.servo!r}")
        if not self.swing_limit_rad > 0.0:
            raise ValueError(f"swing limit must be positive, got {self.swing_limit_rad!r}")

    @property
    def is_paper(self) -> bool:
        """Nothing but the position limit: the paper's actuator (the plant takes its short path)."""
        return self.servo == "ideal" and self.rate_limit_rad_s is None and self.dead_band_rad == 0.0 \
            and self.delay_periods == 0


@dataclass
class SwingLimiter:
    """Clips each commanded swing angle to +/- limit_rad and counts every clip.

    A clip is counted per channel per control update, so the counts say how many
    periods each actuator spent against its stop. A non-finite command (NaN, inf) is
    never applied: that channel holds its previous output, and the hold is counted.
    """

    limit_rad: float
    saturation_counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))
    non_finite_counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))
    last: Command = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not self.limit_rad > 0.0:
            raise ValueError(f"swing limit must be positive, got {self.limit_rad!r}")

    def __call__(self, command: Command) -> Command:
        lim = self.limit_rad
        out = []
        for name, value, previous in zip(CHANNELS, command, self.last):
            value, outcome = guarded(value, previous, lim)
            if outcome == HELD:
                self.non_finite_counts[name] += 1
            elif outcome == CLIPPED:
                self.saturation_counts[name] += 1
            out.append(value)
        self.last = (out[0], out[1], out[2])
        return self.last

    def peek(self, command: Command) -> Command:
        """What a call would give, counting nothing and keeping the last output (a command that
        never acts, such as the last sample's answer, is not a period against the stop)."""
        a, b, c = (guarded(v, previous, self.limit_rad)[0] for v, previous in zip(command, self.last))
        return (a, b, c)


# Bits of a servo kernel's "limited" mask: rate limit of channel i at 1 << i, stop at 8 << i.
RATE_BIT, STOP_BIT = 1, 8


@kernel
def limits_of(mask: int) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(rate limited, at the stop) per channel, each 1 or 0, from a servo kernel's mask: what a
    period adds to the counts of limited periods."""
    return ((_bit(mask, RATE_BIT), _bit(mask, RATE_BIT << 1), _bit(mask, RATE_BIT << 2)),
            (_bit(mask, STOP_BIT), _bit(mask, STOP_BIT << 1), _bit(mask, STOP_BIT << 2)))


@kernel
def _bit(mask: int, bit: int) -> int:
    return 1 if mask & bit else 0


class ServoNumbers(NamedTuple):
    """The servo as the kernels see it (a tuple numba compiles, read by name)."""

    limit_rad: float
    time_constant_s: float
    natural_frequency_rad_s: float
    damping_ratio: float
    rate_limit_rad_s: float  # inf: none
    dead_band_rad: float


def servo_numbers(c: ActuatorConfig) -> ServoNumbers:
    return ServoNumbers(c.swing_limit_rad, c.servo_time_constant_s, c.servo_natural_frequency_rad_s,
                        c.servo_damping_ratio, math.inf if c.rate_limit_rad_s is None else c.rate_limit_rad_s,
                        c.dead_band_rad)


@kernel
def dead_band(error: float, band: float) -> float:
    if band <= 0.0:
        return error
    if error > band:
        return error - band
    if error < -band:
        return error + band
    return 0.0


@kernel
def _ideal_channel(now: float, command: float, most: float, band: float, limit: float) -> tuple[float, int]:
    # The command itself where nothing limits it (now + (command - now) need not be command).
    pos = command if band <= 0.0 else now + dead_band(command - now, band)
    limited = 0
    if abs(pos - now) > most:
        pos = now + math.copysign(most, pos - now)
        limited |= RATE_BIT
    if abs(pos) >= limit:
        pos = math.copysign(limit, pos)
        limited |= STOP_BIT
    return pos, limited


@kernel
def ideal_servo(position: Command, command: Command, length_s: float, servo: ServoNumbers) -> tuple[Command, int]:
    """Ideal servo with dead band, rate and position limits: where it stands after a piece
    of `length_s` under `command`, and the limited mask."""
    limit, rate_limit, band = servo.limit_rad, servo.rate_limit_rad_s, servo.dead_band_rad
    most = rate_limit * length_s if rate_limit < math.inf else math.inf
    p0, f0 = _ideal_channel(position[0], command[0], most, band, limit)
    p1, f1 = _ideal_channel(position[1], command[1], most, band, limit)
    p2, f2 = _ideal_channel(position[2], command[2], most, band, limit)
    return (p0, p1, p2), f0 | (f1 << 1) | (f2 << 2)


@kernel
def _servo_channel(pos: float, vel: float, command: float, second_order: bool,
                   servo: ServoNumbers) -> tuple[float, float, int]:
    limit, tau, wn, zeta, rate_limit, band = servo
    error = dead_band(command - pos, band)
    d_vel = 0.0
    if second_order:
        rate = vel
        d_vel = wn * wn * error - 2.0 * zeta * wn * vel
    else:
        rate = error / tau
    limited = 0
    if abs(rate) > rate_limit:
        rate = math.copysign(rate_limit, rate)
        limited |= RATE_BIT
    if (pos >= limit and rate > 0.0) or (pos <= -limit and rate < 0.0):
        rate = 0.0  # against the stop
        limited |= STOP_BIT
    return rate, d_vel, limited


@kernel
def servo_derivative(position: Command, velocity: Command, command: Command, second_order: bool,
                     servo: ServoNumbers) -> tuple[Command, Command, int]:
    """(d position / dt, d velocity / dt, limited mask) of the dynamic servos."""
    r0, v0, f0 = _servo_channel(position[0], velocity[0], command[0], second_order, servo)
    r1, v1, f1 = _servo_channel(position[1], velocity[1], command[1], second_order, servo)
    r2, v2, f2 = _servo_channel(position[2], velocity[2], command[2], second_order, servo)
    return (r0, r1, r2), (v0, v1, v2), f0 | (f1 << 1) | (f2 << 2)


@kernel
def _constrain_channel(pos: float, vel: float, limit: float, rate_limit: float) -> tuple[float, float, int]:
    limited = 0
    if abs(pos) >= limit:
        pos = math.copysign(limit, pos)
        limited = STOP_BIT
        if vel * pos > 0.0:
            vel = 0.0
    if abs(vel) > rate_limit:
        vel = math.copysign(rate_limit, vel)
    return pos, vel, limited


@kernel
def servo_constrain(position: Command, velocity: Command, servo: ServoNumbers) -> tuple[Command, Command, int]:
    """After a step: the stop holds the nozzle, the rate limit holds the velocity state."""
    limit, rate_limit = servo.limit_rad, servo.rate_limit_rad_s
    p0, v0, f0 = _constrain_channel(position[0], velocity[0], limit, rate_limit)
    p1, v1, f1 = _constrain_channel(position[1], velocity[1], limit, rate_limit)
    p2, v2, f2 = _constrain_channel(position[2], velocity[2], limit, rate_limit)
    return (p0, p1, p2), (v0, v1, v2), f0 | (f1 << 1) | (f2 << 2)


@kernel
def achieved(position: Command, limit: float) -> Command:
    """The deflection a servo state gives: its position, within the stops."""
    return (clip(position[0], limit), clip(position[1], limit), clip(position[2], limit))


def saturated_channels(position_limited: Sequence[bool], commands: Sequence[Sequence[float]],
                       full_scale_rad: float) -> list[bool]:
    """Per channel, whether it was saturated in a period: at the stop, or one of `commands` (the
    command in effect and those that acted in the period) at full scale. The plant's step
    records and an offline run's recording count by this one rule."""
    return [position_limited[i] or any(abs(c[i]) >= full_scale_rad for c in commands) for i in range(3)]


@kernel
def arrival_period(k: int, delay_periods: int) -> int:
    """The period whose arrivals act in period k under a transport delay of whole periods (-1:
    none yet, the servo holds what it had). The plant's live arrivals and the lanes' planned ones
    are looked up by this one rule."""
    return k - delay_periods if k >= delay_periods else -1


@dataclass
class Servos:
    """The three channels' servo states, the transport delay's arrivals (a ring of periods), and
    what limited them: the shell around the kernels above (plant_server/period.py flies them)."""

    config: ActuatorConfig
    position_rad: Command = (0.0, 0.0, 0.0)
    velocity_rad_s: Command = (0.0, 0.0, 0.0)
    limited: int = 0  # mask (RATE_BIT, STOP_BIT) of the last period
    rate_limited_periods: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))
    position_limited_periods: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))

    def __post_init__(self) -> None:
        self.numbers = servo_numbers(self.config)
        self.kind = SERVO_KINDS.index(self.config.servo)
        # Each period's arrivals, (offset_s, command) in a list, kept for as many periods as they wait.
        self._arrivals: list[list[tuple[float, Command]]] = [[] for _ in range(self.config.delay_periods + 1)]

    def delayed(self, k: int, actuations: list[tuple[float, Command]]) -> list[tuple[float, Command]]:
        """The commands that act in period k (`arrival_period`), `actuations` having arrived in it."""
        d = self.config.delay_periods
        if not d:
            return actuations
        slots = len(self._arrivals)
        self._arrivals[k % slots] = actuations
        source = arrival_period(k, d)
        return self._arrivals[source % slots] if source >= 0 else []

    @property
    def rate_limited(self) -> list[bool]:
        return [bool(f) for f in limits_of(self.limited)[0]]

    @property
    def position_limited(self) -> list[bool]:
        return [bool(f) for f in limits_of(self.limited)[1]]

    def end_period(self, limited: int) -> None:
        self.limited = limited
        rate, stop = limits_of(limited)
        for i, name in enumerate(CHANNELS):
            self.rate_limited_periods[name] += rate[i]
            self.position_limited_periods[name] += stop[i]
