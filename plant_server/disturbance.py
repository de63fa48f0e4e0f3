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
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rig_support.axes import PITCH, ROLL, YAW
from rig_support.jit import kernel


class AxisNumbers(NamedTuple):
    """An axis's disturbance as the kernels take it (a tuple numba compiles, read by name); a
    run's is the three axes' (pitch, yaw, roll), `Disturbances`."""

    step_rad_s2: float
    step_time_s: float
    ramp_rad_s3: float
    ramp_start_s: float
    gust_amplitude_rad_s2: float
    gust_start_s: float
    gust_duration_s: float
    turbulence_rms_rad_s2: float
    turbulence_time_constant_s: float


AXIS_FIELDS = AxisNumbers._fields
Disturbances = tuple[AxisNumbers, AxisNumbers, AxisNumbers]
NO_DISTURBANCE: Disturbances = (AxisNumbers(*(0.0,) * len(AXIS_FIELDS)),) * 3  # an undisturbed run's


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

    @property
    def numbers(self) -> AxisNumbers:
        return AxisNumbers(*(float(getattr(self, name)) for name in AXIS_FIELDS))


@kernel
def axis_deterministic(t_s: float, a: AxisNumbers) -> float:
    """Step + ramp + 1-cosine gust of one axis."""
    step, step_time, ramp, ramp_start = a.step_rad_s2, a.step_time_s, a.ramp_rad_s3, a.ramp_start_s
    gust, gust_start, gust_duration = a.gust_amplitude_rad_s2, a.gust_start_s, a.gust_duration_s
    out = 0.0
    if step != 0.0 and t_s >= step_time:
        out += step
    if ramp != 0.0 and t_s >= ramp_start:
        out += ramp * (t_s - ramp_start)
    if gust != 0.0 and gust_duration != 0.0 and gust_start <= t_s <= gust_start + gust_duration:
        out += 0.5 * gust * (1.0 - math.cos(2.0 * math.pi * (t_s - gust_start) / gust_duration))
    return out


@kernel
def body_accelerations(t_s: float, d: Disturbances, turbulence: tuple[float, float, float]) -> tuple[
        float, float, float]:
    """(about x: roll, about y: yaw, about z: pitch) at time t; d and turbulence are (pitch, yaw, roll)."""
    return (axis_deterministic(t_s, d[ROLL]) + turbulence[ROLL], axis_deterministic(t_s, d[YAW]) + turbulence[YAW],
            axis_deterministic(t_s, d[PITCH]) + turbulence[PITCH])


@kernel
def turbulence_step(x: tuple[float, float, float], decay: tuple[float, float, float],
                    rms: tuple[float, float, float], e: tuple[float, float, float]) -> tuple[float, float, float]:
    """The first-order Gauss-Markov turbulence one period on, e standard normal draws."""
    return (decay[0] * x[0] + math.sqrt(1.0 - decay[0] * decay[0]) * rms[0] * e[0],
            decay[1] * x[1] + math.sqrt(1.0 - decay[1] * decay[1]) * rms[1] * e[1],
            decay[2] * x[2] + math.sqrt(1.0 - decay[2] * decay[2]) * rms[2] * e[2])


@kernel
def stationary_turbulence(rms: tuple[float, float, float], e: tuple[float, float, float]) -> tuple[float, float, float]:
    """The turbulence's first sample, drawn from its stationary distribution (e standard normal)."""
    return (rms[0] * e[0], rms[1] * e[1], rms[2] * e[2])


@dataclass(frozen=True)
class DisturbanceConfig:
    seed: int = 0
    pitch: AxisDisturbance = AxisDisturbance()
    yaw: AxisDisturbance = AxisDisturbance()
    roll: AxisDisturbance = AxisDisturbance()

    @property
    def active(self) -> bool:
        return self.pitch.active or self.yaw.active or self.roll.active

    @property
    def axes(self) -> tuple[AxisDisturbance, AxisDisturbance, AxisDisturbance]:
        return (self.pitch, self.yaw, self.roll)

    @property
    def numbers(self) -> Disturbances:
        return (self.pitch.numbers, self.yaw.numbers, self.roll.numbers)

    @property
    def turbulent(self) -> bool:
        return any(a.turbulence_rms_rad_s2 for a in self.axes)

    def decay(self, rate_hz: float) -> tuple[float, float, float]:
        """exp(-1 / (f T)) per axis: the turbulence filter discretised at the loop rate."""
        p, y, r = (math.exp(-1.0 / (rate_hz * a.turbulence_time_constant_s)) for a in self.axes)
        return (p, y, r)

    @property
    def rms(self) -> tuple[float, float, float]:
        return (self.pitch.turbulence_rms_rad_s2, self.yaw.turbulence_rms_rad_s2, self.roll.turbulence_rms_rad_s2)


def standard_normals(rng: np.random.Generator) -> tuple[float, float, float]:
    e = rng.standard_normal(3)
    return (float(e[0]), float(e[1]), float(e[2]))


@dataclass
class Disturbance:
    """The disturbance process of one run: the turbulence state and its random numbers."""

    config: DisturbanceConfig
    rate_hz: float
    turbulence: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.config.seed)
        self.numbers = self.config.numbers
        self._decay = self.config.decay(self.rate_hz)
        self._rms = self.config.rms
        self._turbulent = self.config.turbulent
        if self._turbulent:
            self.turbulence = stationary_turbulence(self._rms, standard_normals(self.rng))

    def advance(self) -> None:
        """Move the turbulence on by one period (call once per period, after using it)."""
        if self._turbulent:
            self.turbulence = turbulence_step(self.turbulence, self._decay, self._rms, standard_normals(self.rng))
