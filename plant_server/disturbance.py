"""Disturbing angular accelerations about each body axis (rad/s^2), added to the model's
moment equations: pitch to w_z', yaw to w_y', roll to w_x'.

Per axis, the sum of:
  step        amplitude from step_time_s on
  ramp        slope (rad/s^3) x (t - ramp_start_s) from ramp_start_s on
  1-cosine    A/2 (1 - cos(2 pi (t - start) / duration)) for start <= t <= start + duration
  turbulence  white noise through a first-order filter of time constant T, discretised
              exactly at the loop rate: x_k+1 = a x_k + sqrt(1 - a^2) rms e_k, a = exp(-1/(f T)),
              so its standard deviation is `rms` at any rate; held over each period.
The deterministic parts are functions of continuous time, evaluated inside the RK4 stages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

AXES = ("pitch", "yaw", "roll")


@dataclass(frozen=True)
class AxisDisturbance:
    step_rad_s2: float = 0.0
    step_time_s: float = 0.0
    ramp_rad_s3: float = 0.0
    ramp_start_s: float = 0.0
    gust_amplitude_rad_s2: float = 0.0
    gust_start_s: float = 0.0
    gust_duration_s: float = 0.0
    turbulence_rms_rad_s2: float = 0.0
    turbulence_time_constant_s: float = 0.1

    @property
    def active(self) -> bool:
        return bool(self.step_rad_s2 or self.ramp_rad_s3 or (self.gust_amplitude_rad_s2 and self.gust_duration_s)
                    or self.turbulence_rms_rad_s2)

    def deterministic(self, t_s: float) -> float:
        out = 0.0
        if self.step_rad_s2 and t_s >= self.step_time_s:
            out += self.step_rad_s2
        if self.ramp_rad_s3 and t_s >= self.ramp_start_s:
            out += self.ramp_rad_s3 * (t_s - self.ramp_start_s)
        if self.gust_amplitude_rad_s2 and self.gust_duration_s and \
                self.gust_start_s <= t_s <= self.gust_start_s + self.gust_duration_s:
            out += 0.5 * self.gust_amplitude_rad_s2 * (
                1.0 - math.cos(2.0 * math.pi * (t_s - self.gust_start_s) / self.gust_duration_s))
        return out


@dataclass(frozen=True)
class DisturbanceConfig:
    seed: int = 0
    pitch: AxisDisturbance = AxisDisturbance()
    yaw: AxisDisturbance = AxisDisturbance()
    roll: AxisDisturbance = AxisDisturbance()

    @property
    def active(self) -> bool:
        return self.pitch.active or self.yaw.active or self.roll.active


@dataclass
class Disturbance:
    """The disturbance process of one run: turbulence state and the profile."""

    config: DisturbanceConfig
    rate_hz: float
    turbulence: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.config.seed)
        self._axes = (self.config.pitch, self.config.yaw, self.config.roll)
        self._decay = [math.exp(-1.0 / (self.rate_hz * a.turbulence_time_constant_s)) for a in self._axes]
        self._turbulent = any(a.turbulence_rms_rad_s2 for a in self._axes)
        if self._turbulent:  # start in the stationary distribution
            e = self.rng.standard_normal(3)
            self.turbulence = [a.turbulence_rms_rad_s2 * float(x) for a, x in zip(self._axes, e)]

    def advance(self) -> None:
        """Move the turbulence on by one period (call once per period, after using it)."""
        if not self._turbulent:
            return
        e = self.rng.standard_normal(3)
        self.turbulence = [d * x + math.sqrt(1.0 - d * d) * a.turbulence_rms_rad_s2 * float(w)
                           for d, x, a, w in zip(self._decay, self.turbulence, self._axes, e)]

    def body_accelerations(self, t_s: float) -> tuple[float, float, float]:
        """(about x: roll, about y: yaw, about z: pitch) at time t within the current period."""
        p, y, r = self._axes
        return (r.deterministic(t_s) + self.turbulence[2], y.deterministic(t_s) + self.turbulence[1],
                p.deterministic(t_s) + self.turbulence[0])
