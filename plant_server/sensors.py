"""What the autopilot measures: rate gyros and an attitude, from the true state.

Per body axis (x roll, y yaw, z pitch), each sample k at the loop rate f:

  gyro_k = w_k + b_k + n_k,   n_k ~ N(0, (N_d sqrt(f))^2)   white noise of density N_d
  b_k+1 = b_k + sigma_b sqrt(1/f) e_k,  e_k ~ N(0, 1)      bias random walk of density sigma_b
  b_0 = the constant bias; then quantised to the rate step (round to nearest).

A white noise of density N_d [rad/s/sqrt(Hz)] sampled at f has variance N_d^2 f: the
density is a property of the sensor, the variance follows from the rate.

The attitude is one of:
  "reference"   the true Euler angles plus white noise of attitude_noise_rad (an attitude
                reference unit: no drift);
  "integrated"  the measured rates integrated through the Euler kinematics from the true
                initial attitude (a strapdown solution: it drifts with the gyro bias).

The whole measurement is delayed by delay_periods samples (the first sample repeated
before). Random numbers come from one numpy Generator seeded by the scenario.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from plant_server.vehicle import State

ATTITUDE_SOURCES = ("reference", "integrated")


@dataclass(frozen=True)
class SensorConfig:
    enabled: bool = False  # False: the autopilot sees the true state (the paper)
    seed: int = 0
    gyro_noise_density_rad_s_per_rthz: float = 0.0
    gyro_bias_rad_s: float = 0.0
    gyro_bias_walk_rad_s_per_rts: float = 0.0
    rate_quantization_rad_s: float = 0.0
    attitude: str = "reference"
    attitude_noise_rad: float = 0.0
    delay_periods: int = 0

    def __post_init__(self) -> None:
        if self.attitude not in ATTITUDE_SOURCES:
            raise ValueError(f"attitude must be one of {ATTITUDE_SOURCES}, got {self.attitude!r}")


def quantise(value: float, step: float) -> float:
    return value if step <= 0.0 else round(value / step) * step


def euler_rates(phi: float, psi: float, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
    """(phi', psi', theta') from body rates: the model's kinematics without earth rate."""
    sf, cf = math.sin(phi), math.cos(phi)
    along = wy * sf + wz * cf
    return (wx + math.tan(psi) * along, wy * cf - wz * sf, along / math.cos(psi))


class Sensors:
    def __init__(self, config: SensorConfig, rate_hz: float, initial: State) -> None:
        self.config = config
        self.period_s = 1.0 / rate_hz
        self.rng = np.random.default_rng(config.seed)
        self.white_sd = config.gyro_noise_density_rad_s_per_rthz * math.sqrt(rate_hz)
        self.walk_sd = config.gyro_bias_walk_rad_s_per_rts * math.sqrt(self.period_s)
        self.bias = [config.gyro_bias_rad_s] * 3
        self.attitude = list(initial[:3])  # the integrated solution (phi, psi, theta)
        self._queue: deque[State] = deque()

    def measure(self, true: State) -> State:
        """The measured state for true state `true` (call once per sample, in order)."""
        c = self.config
        noise = self.rng.standard_normal(3) * self.white_sd if self.white_sd else (0.0, 0.0, 0.0)
        gyro = [quantise(true[3 + i] + self.bias[i] + float(noise[i]), c.rate_quantization_rad_s) for i in range(3)]
        if self.walk_sd:
            steps = self.rng.standard_normal(3) * self.walk_sd
            self.bias = [b + float(s) for b, s in zip(self.bias, steps)]
        if c.attitude == "integrated":
            angles = tuple(self.attitude)
            # Forward Euler over the next period with the rates measured now.
            phi, psi, _ = self.attitude
            rates = euler_rates(phi, psi, *gyro)
            self.attitude = [a + self.period_s * r for a, r in zip(self.attitude, rates)]
        else:
            if c.attitude_noise_rad:
                n = self.rng.standard_normal(3) * c.attitude_noise_rad
                angles = (true[0] + float(n[0]), true[1] + float(n[1]), true[2] + float(n[2]))
            else:
                angles = true[:3]
        measured: State = (angles[0], angles[1], angles[2], gyro[0], gyro[1], gyro[2])
        if not c.delay_periods:
            return measured
        if not self._queue:
            self._queue.extend([measured] * c.delay_periods)
        self._queue.append(measured)
        return self._queue.popleft()
