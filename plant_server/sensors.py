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
before). Random numbers come from one numpy Generator seeded by the scenario, drawn outside
the kernel (`sense`), so the batch engine draws each lane's the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_server.vehicle import State, euler_rates
from rig_support.axes import PHI, PSI, THETA, W_X, W_Y, W_Z
from rig_support.jit import kernel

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


@kernel
def quantise(value: float, step: float) -> float:
    return value if step <= 0.0 else round(value / step) * step


def sensor_numbers(config: SensorConfig, rate_hz: float) -> tuple[float, float, float, float]:
    """(white noise sd, bias walk sd per sample, rate quantum, attitude noise sd)."""
    return (config.gyro_noise_density_rad_s_per_rthz * math.sqrt(rate_hz),
            config.gyro_bias_walk_rad_s_per_rts * math.sqrt(1.0 / rate_hz), config.rate_quantization_rad_s,
            config.attitude_noise_rad)


def draw_widths(config: SensorConfig, rate_hz: float) -> tuple[int, int, int]:
    """Standard normals drawn per sample for (white noise, bias walk, attitude noise): 3 or 0."""
    white, walk, _, attitude = sensor_numbers(config, rate_hz)
    return (3 if white else 0, 3 if walk else 0, 3 if config.attitude != "integrated" and attitude else 0)


@kernel
def sense(true: State, bias: tuple[float, float, float], attitude: tuple[float, float, float],
          draws: np.ndarray, numbers: tuple[float, float, float, float], integrated: bool,
          period_s: float) -> tuple[State, tuple[float, float, float], tuple[float, float, float]]:
    """(measured state, next bias, next integrated attitude) for one sample.

    `draws` holds this sample's standard normals in the order the scalar Generator draws
    them: white noise, bias walk, attitude noise, three each, only those whose sd is not 0.
    """
    white_sd, walk_sd, quantum, attitude_sd = numbers
    o = 0
    n0 = n1 = n2 = 0.0
    if white_sd != 0.0:
        n0, n1, n2 = draws[0] * white_sd, draws[1] * white_sd, draws[2] * white_sd
        o = 3
    g0 = quantise(true[W_X] + bias[0] + n0, quantum)
    g1 = quantise(true[W_Y] + bias[1] + n1, quantum)
    g2 = quantise(true[W_Z] + bias[2] + n2, quantum)
    if walk_sd != 0.0:
        bias = (bias[0] + draws[o] * walk_sd, bias[1] + draws[o + 1] * walk_sd, bias[2] + draws[o + 2] * walk_sd)
        o += 3
    if integrated:
        angles = attitude
        # Forward Euler over the next period with the rates measured now.
        r = euler_rates(attitude[0], attitude[1], g0, g1, g2)
        attitude = (attitude[0] + period_s * r[0], attitude[1] + period_s * r[1], attitude[2] + period_s * r[2])
    elif attitude_sd != 0.0:
        angles = (true[PHI] + draws[o] * attitude_sd, true[PSI] + draws[o + 1] * attitude_sd,
                  true[THETA] + draws[o + 2] * attitude_sd)
    else:
        angles = (true[PHI], true[PSI], true[THETA])
    return (angles[0], angles[1], angles[2], g0, g1, g2), bias, attitude


@kernel
def delayed(history: np.ndarray, k: int, delay: int, value: State) -> State:
    """Sample k's measurement `delay` samples late (sample 0's until there is one that old):
    `history` keeps the last delay + 1 samples (rows beyond are unused)."""
    rows = delay + 1
    for q in range(6):
        history[k % rows, q] = value[q]
    j = max(0, k - delay) % rows
    return (history[j, 0], history[j, 1], history[j, 2], history[j, 3], history[j, 4], history[j, 5])


class Sensors:
    """One run's sensors: bias, strapdown attitude, the delay's history and random numbers (the
    shell around `sense` and `delayed`)."""

    def __init__(self, config: SensorConfig, rate_hz: float, initial: State) -> None:
        self.config = config
        self.period_s = 1.0 / rate_hz
        self.rng = np.random.default_rng(config.seed)
        self.numbers = sensor_numbers(config, rate_hz)
        self.width = sum(draw_widths(config, rate_hz))
        self.integrated = config.attitude == "integrated"
        b = config.gyro_bias_rad_s
        self.bias = (b, b, b)
        self.attitude = (initial[PHI], initial[PSI], initial[THETA])  # the integrated solution
        self._history = np.zeros((config.delay_periods + 1, 6))
        self._samples = 0
        self._none = np.zeros(0)

    def measure(self, true: State) -> State:
        """The measured state for true state `true` (call once per sample, in order)."""
        draws = self.rng.standard_normal(self.width) if self.width else self._none
        measured, self.bias, self.attitude = sense(true, self.bias, self.attitude, draws, self.numbers,
                                                   self.integrated, self.period_s)
        measured = tuple(map(float, measured))  # type: ignore[assignment]
        d = self.config.delay_periods
        if not d:
            return measured
        out = delayed(self._history, self._samples, d, measured)
        self._samples += 1
        return tuple(map(float, out))  # type: ignore[return-value]
