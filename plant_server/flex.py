"""The vehicle's structure: bending modes and propellant slosh beside the rigid body.

Bending (per lateral channel, any number of modes), each mode i a modal coordinate eta_i:

    eta_i'' + 2 zeta_i w_i eta_i' + w_i^2 eta_i = g_i delta          (g_i: modal force per unit swing)

The attitude sensor and the rate gyro sit at one station and read the rigid angle and rate plus
sum(sigma_i eta_i) and sum(sigma_i eta_i') (sigma_i: the mode slope there), before the sensor
models. Bending does not act on the rigid body (the modes are orthogonal to it); the swing that
drives them is the achieved deflection, servo dynamics and stops included.

Slosh (per lateral channel, per tank): a spring-mass at the tank, in the torque-coupled form. The
paper's model has no lateral translation, so the mass is driven by the body's angular acceleration
at the tank's lever arm l and pushes back on the vehicle with its spring force at that arm. With
s = xi / l (the mass's displacement over its arm, dimensionless) and mu = m l^2 / I (its share of
the pitch inertia):

    s'' + 2 zeta w s' + w^2 s = -w_dot                  (w_dot: the body's angular acceleration)
    w_dot = (rigid moments) + mu w^2 s

Left out: the translation the lateral force also causes (and its aerodynamic moment), the mass's
weight (the pendulum's gravity stiffness is folded into w), and the tank's own inertia; no sensor
reads the slosh mass.

Numbers the kernels take, one row per mode (`MODE_COLUMNS`), the state two numbers per mode
(displacement, its rate), integrated in the same RK4 steps as the rigid body
(plant_server/period.py). With no modes the period takes its rigid paths unchanged. A mode's
parameters may follow the flight-time schedule (`modes_at`: its rows interpolated at each stage).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_server.schedule import CoefficientSchedule, interpolated
from plant_server.vehicle import State
from rig_support.axes import CHANNELS, PHI, PITCH, PSI, ROLL, THETA, W_X, W_Y, W_Z, YAW
from rig_support.jit import kernel

MODE_CHANNELS = CHANNELS[:ROLL]  # the lateral channels (pitch, yaw), their indices the channels' own; no torsion
BENDING, SLOSH = 0, 1
# A mode's row: channel index (MODE_CHANNELS), kind, w [rad/s], zeta, gain (bending: g [1/s^2 per
# rad of swing]; slosh: mu), slope (bending: sigma [rad per unit eta]; slosh: 0).
MODE_COLUMNS = ("channel", "kind", "frequency_rad_s", "damping_ratio", "gain", "slope")
COL_CHANNEL, COL_KIND, COL_FREQUENCY, COL_DAMPING, COL_GAIN, COL_SLOPE = range(len(MODE_COLUMNS))
NO_MODE_SCHEDULE = np.zeros((0, 0, len(MODE_COLUMNS)))
# A mode's scheduled parameter by its scenario key, and the column of its row it sets.
MODE_KEY_COLUMNS = {"frequency_rad_s": COL_FREQUENCY, "damping_ratio": COL_DAMPING, "modal_gain_per_s2": COL_GAIN,
                    "mass_ratio": COL_GAIN, "slope_at_sensor": COL_SLOPE}


@dataclass(frozen=True)
class BendingMode:
    channel: str  # "pitch" or "yaw"
    frequency_rad_s: float
    damping_ratio: float
    modal_gain_per_s2: float  # g: the mode's generalised force per radian of swing
    slope_at_sensor: float  # sigma: rad of sensed angle per unit of eta


@dataclass(frozen=True)
class SloshMode:
    channel: str
    frequency_rad_s: float
    damping_ratio: float
    mass_ratio: float  # mu = m l^2 / I


@dataclass(frozen=True)
class Structure:
    bending: tuple[BendingMode, ...] = ()
    slosh: tuple[SloshMode, ...] = ()

    @property
    def active(self) -> bool:
        return bool(self.bending or self.slosh)

    @property
    def bent_channels(self) -> tuple[str, ...]:
        """The lateral channels with a bending mode, in MODE_CHANNELS order."""
        return tuple(ch for ch in MODE_CHANNELS if any(m.channel == ch for m in self.bending))

    @property
    def numbers(self) -> np.ndarray:
        """(modes, MODE_COLUMNS): bending modes first, then slosh, in the order given."""
        rows = [(MODE_CHANNELS.index(m.channel), BENDING, m.frequency_rad_s, m.damping_ratio, m.modal_gain_per_s2,
                 m.slope_at_sensor) for m in self.bending]
        rows += [(MODE_CHANNELS.index(m.channel), SLOSH, m.frequency_rad_s, m.damping_ratio, m.mass_ratio, 0.0)
                 for m in self.slosh]
        return np.array(rows, dtype=float).reshape(len(rows), len(MODE_COLUMNS))

    def row_of(self, kind: str, channel: str, index: int) -> int | None:
        """The row in `numbers` of the index-th mode of that kind in that channel (None: none)."""
        modes = self.bending if kind == "bending" else self.slosh
        rows = [i for i, m in enumerate(modes) if m.channel == channel]
        if index >= len(rows):
            return None
        return rows[index] + (len(self.bending) if kind == "slosh" else 0)

    def scheduled(self, times: int, entries: dict[tuple[str, str, int, str], tuple[float, ...]]) -> np.ndarray:
        """(times, modes, MODE_COLUMNS): the rows at each schedule time, the entries
        {(kind, channel, index, key): one value per time} set, the rest as in `numbers`."""
        base = self.numbers
        out = np.repeat(base[None, :, :], times, axis=0)
        for (kind, channel, index, key), values in entries.items():
            row = self.row_of(kind, channel, index)
            if row is None:
                raise ValueError(f"no {kind} mode {index} in {channel}")
            out[:, row, MODE_KEY_COLUMNS[key]] = values
        return out


NO_STRUCTURE = Structure()


@kernel
def modes_at(tf: float, modes: np.ndarray, times: np.ndarray, mode_schedule: np.ndarray,
             out: np.ndarray) -> np.ndarray:
    """The modes' rows at flight time tf: interpolated in the schedule's rows (held beyond its
    ends, as the coefficients are), or `modes` itself when nothing is scheduled."""
    if mode_schedule.shape[0] == 0:
        return modes
    n = len(times)
    i = 0  # bisect_right: how many times are <= tf
    while i < n and times[i] <= tf:
        i += 1
    for r in range(modes.shape[0]):
        for c in range(modes.shape[1]):
            out[r, c] = interpolated(times, mode_schedule[:, r, c], i, tf)
    return out


@kernel
def slosh_reaction(modes: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """(about y, about z): the slosh masses' angular accelerations on the body (yaw, pitch)."""
    yaw = pitch = 0.0
    for i in range(modes.shape[0]):
        if modes[i, COL_KIND] == SLOSH:
            w = modes[i, COL_FREQUENCY]
            a = modes[i, COL_GAIN] * w * w * q[2 * i]
            if modes[i, COL_CHANNEL] == PITCH:
                pitch += a
            else:
                yaw += a
    return yaw, pitch


@kernel
def modal_derivative(modes: np.ndarray, q: np.ndarray, dx: State, deflection: tuple[float, float, float],
                     out: np.ndarray) -> None:
    """d q / dt into `out`, given the rigid derivative dx (for slosh) and the achieved swing."""
    for i in range(modes.shape[0]):
        pitch = modes[i, COL_CHANNEL] == PITCH
        w, zeta = modes[i, COL_FREQUENCY], modes[i, COL_DAMPING]
        eta, rate = q[2 * i], q[2 * i + 1]
        if modes[i, COL_KIND] == BENDING:
            force = modes[i, COL_GAIN] * (deflection[PITCH] if pitch else deflection[YAW])
        else:
            force = -(dx[W_Z] if pitch else dx[W_Y])
        out[2 * i] = rate
        out[2 * i + 1] = force - 2.0 * zeta * w * rate - w * w * eta


@kernel
def sensed(x: State, modes: np.ndarray, q: np.ndarray) -> State:
    """The rigid state as the sensor station sees it: each bending mode's slope times its
    displacement on the angle, times its rate on the gyro."""
    if modes.shape[0] == 0:
        return x
    d_pitch = r_pitch = d_yaw = r_yaw = 0.0
    for i in range(modes.shape[0]):
        if modes[i, COL_KIND] == BENDING:
            sigma = modes[i, COL_SLOPE]
            if modes[i, COL_CHANNEL] == PITCH:
                d_pitch += sigma * q[2 * i]
                r_pitch += sigma * q[2 * i + 1]
            else:
                d_yaw += sigma * q[2 * i]
                r_yaw += sigma * q[2 * i + 1]
    return (x[PHI], x[PSI] + d_yaw, x[THETA] + d_pitch, x[W_X], x[W_Y] + r_yaw, x[W_Z] + r_pitch)


def rows_at(structure: Structure, schedule: CoefficientSchedule | None, t_s: float) -> np.ndarray:
    """The modes' rows at run time t_s (the schedule's start_time_s + t_s on its table), by the
    kernel the plant flies (for the margins' frozen-time points)."""
    base = structure.numbers
    if schedule is None or not schedule.mode_values:
        return base
    table = structure.scheduled(len(schedule.time_s), schedule.mode_values)
    return np.array(modes_at(schedule.start_time_s + t_s, base, np.array(schedule.time_s), table,
                             np.zeros_like(base)))
