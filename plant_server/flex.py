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
(plant_server/period.py). With no modes the period takes its rigid paths unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_server.vehicle import State
from rig_support.jit import kernel

MODE_CHANNELS = ("pitch", "yaw")  # lateral channels; roll torsion is not modelled
BENDING, SLOSH = 0, 1
# A mode's row: channel index (MODE_CHANNELS), kind, w [rad/s], zeta, gain (bending: g [1/s^2 per
# rad of swing]; slosh: mu), slope (bending: sigma [rad per unit eta]; slosh: 0).
MODE_COLUMNS = ("channel", "kind", "frequency_rad_s", "damping_ratio", "gain", "slope")
NO_MODES = np.zeros((0, len(MODE_COLUMNS)))
# The state's slots each channel's mode acts on: (angle, rate, swing) in (phi, psi, theta, w_x,
# w_y, w_z) and (delta_theta, delta_psi, delta_phi).
PITCH_ANGLE, PITCH_RATE, YAW_ANGLE, YAW_RATE = 2, 5, 1, 4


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
    def numbers(self) -> np.ndarray:
        """(modes, MODE_COLUMNS): bending modes first, then slosh, in the order given."""
        rows = [(MODE_CHANNELS.index(m.channel), BENDING, m.frequency_rad_s, m.damping_ratio, m.modal_gain_per_s2,
                 m.slope_at_sensor) for m in self.bending]
        rows += [(MODE_CHANNELS.index(m.channel), SLOSH, m.frequency_rad_s, m.damping_ratio, m.mass_ratio, 0.0)
                 for m in self.slosh]
        return np.array(rows, dtype=float).reshape(len(rows), len(MODE_COLUMNS))


NO_STRUCTURE = Structure()


@kernel
def slosh_reaction(modes: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """(about y, about z): the slosh masses' angular accelerations on the body (yaw, pitch)."""
    yaw = pitch = 0.0
    for i in range(modes.shape[0]):
        if modes[i, 1] == SLOSH:
            w = modes[i, 2]
            a = modes[i, 4] * w * w * q[2 * i]
            if modes[i, 0] == 0.0:
                pitch += a
            else:
                yaw += a
    return yaw, pitch


@kernel
def modal_derivative(modes: np.ndarray, q: np.ndarray, dx: State, deflection: tuple[float, float, float],
                     out: np.ndarray) -> None:
    """d q / dt into `out`, given the rigid derivative dx (for slosh) and the achieved swing."""
    for i in range(modes.shape[0]):
        pitch = modes[i, 0] == 0.0
        w, zeta = modes[i, 2], modes[i, 3]
        eta, rate = q[2 * i], q[2 * i + 1]
        if modes[i, 1] == BENDING:
            force = modes[i, 4] * (deflection[0] if pitch else deflection[1])
        else:
            force = -(dx[PITCH_RATE] if pitch else dx[YAW_RATE])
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
        if modes[i, 1] == BENDING:
            sigma = modes[i, 5]
            if modes[i, 0] == 0.0:
                d_pitch += sigma * q[2 * i]
                r_pitch += sigma * q[2 * i + 1]
            else:
                d_yaw += sigma * q[2 * i]
                r_yaw += sigma * q[2 * i + 1]
    return (x[0], x[1] + d_yaw, x[2] + d_pitch, x[3], x[4] + r_yaw, x[5] + r_pitch)
