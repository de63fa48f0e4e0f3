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
(plant_server/plant.py), so the nozzle moves within the period.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from plant_server.vehicle import Command

CHANNELS = ("pitch", "yaw", "roll")
SERVO_KINDS = ("ideal", "first_order", "second_order")


@dataclass(frozen=True)
class ActuatorConfig:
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
        """Nothing but the position limit: the paper's actuator, on the exact old path."""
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
            if not math.isfinite(value):
                value = previous
                self.non_finite_counts[name] += 1
            elif value > lim:
                value = lim
                self.saturation_counts[name] += 1
            elif value < -lim:
                value = -lim
                self.saturation_counts[name] += 1
            out.append(value)
        self.last = (out[0], out[1], out[2])
        return self.last


def _dead_band(error: float, band: float) -> float:
    if band <= 0.0:
        return error
    if error > band:
        return error - band
    if error < -band:
        return error + band
    return 0.0


@dataclass
class Servos:
    """The three channels' servo states and what limited them during the last period."""

    config: ActuatorConfig
    position_rad: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity_rad_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rate_limited: list[bool] = field(default_factory=lambda: [False, False, False])
    position_limited: list[bool] = field(default_factory=lambda: [False, False, False])
    rate_limited_periods: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))
    position_limited_periods: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))

    def __post_init__(self) -> None:
        # One list of (offset_s, command) per period: the delay shifts arrivals by whole periods.
        self._delayed: deque[list[tuple[float, Command]]] = deque([[] for _ in range(self.config.delay_periods)])

    def delayed(self, actuations: list[tuple[float, Command]]) -> list[tuple[float, Command]]:
        """The commands that act this period (those that arrived `delay_periods` periods ago)."""
        if not self._delayed:
            return actuations
        self._delayed.append(actuations)
        return self._delayed.popleft()

    def begin_period(self) -> None:
        self.rate_limited = [False, False, False]
        self.position_limited = [False, False, False]

    def end_period(self) -> None:
        for i, name in enumerate(CHANNELS):
            self.rate_limited_periods[name] += self.rate_limited[i]
            self.position_limited_periods[name] += self.position_limited[i]

    def achieved(self, position: tuple[float, ...] | list[float]) -> Command:
        lim = self.config.swing_limit_rad
        return (min(lim, max(-lim, position[0])), min(lim, max(-lim, position[1])),
                min(lim, max(-lim, position[2])))

    def ideal_step(self, command: Command, period_s: float) -> Command:
        """Ideal servo with dead band, rate and position limits: where it stands this period."""
        c = self.config
        out = []
        for i in range(3):
            now = self.position_rad[i]
            # The command itself where nothing limits it (pos + (cmd - pos) need not be cmd).
            pos = command[i] if c.dead_band_rad <= 0.0 else now + _dead_band(command[i] - now, c.dead_band_rad)
            if c.rate_limit_rad_s is not None:
                most = c.rate_limit_rad_s * period_s
                if abs(pos - now) > most:
                    pos = now + math.copysign(most, pos - now)
                    self.rate_limited[i] = True
            if abs(pos) >= c.swing_limit_rad:
                pos = math.copysign(c.swing_limit_rad, pos)
                self.position_limited[i] = True
            self.position_rad[i] = pos
            out.append(pos)
        return (out[0], out[1], out[2])

    def derivative(self, position: tuple[float, ...], velocity: tuple[float, ...],
                   command: Command) -> tuple[list[float], list[float]]:
        """(d position / dt, d velocity / dt) of the dynamic servos, limits applied."""
        c = self.config
        rate_limit = c.rate_limit_rad_s
        lim = c.swing_limit_rad
        d_pos, d_vel = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        first = c.servo == "first_order"
        wn, zeta = c.servo_natural_frequency_rad_s, c.servo_damping_ratio
        for i in range(3):
            error = _dead_band(command[i] - position[i], c.dead_band_rad)
            if first:
                rate = error / c.servo_time_constant_s
            else:
                rate = velocity[i]
                d_vel[i] = wn * wn * error - 2.0 * zeta * wn * velocity[i]
            if rate_limit is not None and abs(rate) > rate_limit:
                rate = math.copysign(rate_limit, rate)
                self.rate_limited[i] = True
            if (position[i] >= lim and rate > 0.0) or (position[i] <= -lim and rate < 0.0):
                rate = 0.0  # against the stop
                self.position_limited[i] = True
            d_pos[i] = rate
        return d_pos, d_vel

    def constrain(self, position: list[float], velocity: list[float]) -> None:
        """After a step: the stop holds the nozzle, the rate limit holds the velocity state."""
        c = self.config
        lim, rate_limit = c.swing_limit_rad, c.rate_limit_rad_s
        for i in range(3):
            if abs(position[i]) >= lim:
                position[i] = math.copysign(lim, position[i])
                self.position_limited[i] = True
                if velocity[i] * position[i] > 0.0:
                    velocity[i] = 0.0
            if rate_limit is not None and abs(velocity[i]) > rate_limit:
                velocity[i] = math.copysign(rate_limit, velocity[i])
