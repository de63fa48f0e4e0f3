"""Coupled 3-axis rigid-body attitude model of the paper's launch vehicle.

Pure code: state in, state out. No I/O, no clocks, no globals, so the offline
simulator, the real-time plant server, the batch engine and the tests all step the same
functions: the @kernel ones are written once in the subset numba compiles
(rig_support/jit.py) and run interpreted from Python.

State tuple (SI units, radians):
    (phi_rad, psi_rad, theta_rad, w_x_rad_s, w_y_rad_s, w_z_rad_s)
    phi = roll, psi = yaw, theta = pitch; w_x, w_y, w_z body rates about the
    roll, yaw and pitch axes (paper section II).
Command tuple (swing angles, radians):
    (delta_theta_rad, delta_psi_rad, delta_phi_rad)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rig_support.axes import PSI
from rig_support.jit import kernel

EARTH_RATE_RAD_S = 7.292115e-5

State = tuple[float, float, float, float, float, float]
Command = tuple[float, float, float]

ZERO_STATE: State = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

# Beyond this |psi| the Euler-angle kinematics (division by cos psi) are
# ill-conditioned; the model refuses rather than integrate garbage.
MAX_ABS_PSI_RAD = math.radians(85.0)


class ModelDomainError(ValueError):
    """The state left the region where the model is defined (non-finite, cos psi ~ 0)."""


@dataclass(frozen=True)
class VehicleParams:
    """Linearised moment coefficients at the paper's t ~ 38 s operating point.

    pitch/yaw: theta/delta_theta = b / (s^2 + a1 s + a0); roll: phi/delta_phi = b / (s (s + a1)).
    """

    pitch_stiffness_per_s2: float = 40.91
    pitch_damping_per_s: float = 0.1264
    pitch_control_per_s2: float = 48.35
    roll_damping_per_s: float = 0.862
    roll_control_per_s2: float = 91.18
    # The paper gives no I_x, I_c; a slender vehicle has I_x/I_c of order 0.02.
    ix_over_ic: float = 0.02


@dataclass(frozen=True)
class CouplingConfig:
    """Each coupling of paper section III switches on its own."""

    inertia: bool = False
    kinematic: bool = False
    earth_rotation: bool = False
    launch_azimuth_rad: float = math.radians(90.0)
    launch_latitude_rad: float = math.radians(32.0)


def earth_rate_launch_frame(azimuth_rad: float, latitude_rad: float) -> tuple[float, float, float]:
    """Earth rotation rate in launch-frame components: w_E (l13, l23, l33) of the paper.

    The paper's l_le maps earth-frame vectors to the launch frame; only its third
    column matters because w_E lies on the polar (z_e) axis. Longitude drops out.
    """
    cos_b = math.cos(latitude_rad)
    return (
        EARTH_RATE_RAD_S * math.cos(azimuth_rad) * cos_b,
        EARTH_RATE_RAD_S * math.sin(latitude_rad),
        -EARTH_RATE_RAD_S * math.sin(azimuth_rad) * cos_b,
    )


def launch_to_body_matrix(phi_rad: float, psi_rad: float, theta_rad: float) -> tuple[tuple[float, ...], ...]:
    """L_bl: launch-frame components to body-frame components.

    Rotation order of the paper (Fig. 4): theta about z, then psi about the new y,
    then phi about the new x, i.e. L_bl = R_x(phi) R_y(psi) R_z(theta).
    """
    sf, cf = math.sin(phi_rad), math.cos(phi_rad)
    sp, cp = math.sin(psi_rad), math.cos(psi_rad)
    st, ct = math.sin(theta_rad), math.cos(theta_rad)
    return (
        (cp * ct, cp * st, -sp),
        (sf * sp * ct - cf * st, sf * sp * st + cf * ct, sf * cp),
        (cf * sp * ct + sf * st, cf * sp * st - sf * ct, cf * cp),
    )


@dataclass(frozen=True)
class VehicleModel:
    """Parameters and couplings (the kernels take them as `coefficients_of` and two switches)."""

    params: VehicleParams = VehicleParams()
    coupling: CouplingConfig = CouplingConfig()

    @property
    def earth_rate_launch(self) -> tuple[float, float, float]:
        if not (self.coupling.kinematic and self.coupling.earth_rotation):
            return (0.0, 0.0, 0.0)
        return earth_rate_launch_frame(self.coupling.launch_azimuth_rad, self.coupling.launch_latitude_rad)


# The vehicle's numbers in the order the kernels take them ("coefficients", a 9-tuple).
COEFFICIENTS = ("a0", "a1", "b", "r1", "rb", "k", "earth_x", "earth_y", "earth_z")


# The VehicleParams fields of (a0, a1, b, r1, rb), in that order: what a schedule may move.
MOMENT_PARAMETERS = ("pitch_stiffness_per_s2", "pitch_damping_per_s", "pitch_control_per_s2", "roll_damping_per_s",
                     "roll_control_per_s2")


def moment_coefficients(p: VehicleParams) -> tuple[float, float, float, float, float]:
    """(a0, a1, b, r1, rb): the moment coefficients, the part of COEFFICIENTS a schedule moves."""
    a0, a1, b, r1, rb = (getattr(p, name) for name in MOMENT_PARAMETERS)
    return (a0, a1, b, r1, rb)


def coefficients_of(model: VehicleModel) -> tuple[float, ...]:
    """(a0, a1, b, r1, rb, 1 - I_x/I_c, w_E launch x, y, z): the model as the kernels see it."""
    return (*moment_coefficients(model.params), 1.0 - model.params.ix_over_ic, *model.earth_rate_launch)


@kernel
def euler_rates_of(sf: float, cf: float, sp: float, cp: float, wx: float, wy: float,
                   wz: float) -> tuple[float, float, float]:
    """(phi', psi', theta') from body rates relative to the launch frame (paper eq. 33), given
    sin and cos of phi and psi (the rhs has them already).

    These Euler-angle rates replace theta' = w_z, psi' = w_y, phi' = w_x (reading
    "theta' = theta' + theta_k" literally would count the pitch rate twice).
    """
    along = wy * sf + wz * cf
    return (wx + sp / cp * along, wy * cf - wz * sf, along / cp)


@kernel
def euler_rates(phi: float, psi: float, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
    """(phi', psi', theta') from body rates: the vehicle's kinematics, for the strapdown
    attitude of the sensors."""
    return euler_rates_of(math.sin(phi), math.cos(phi), math.sin(psi), math.cos(psi), wx, wy, wz)


@kernel
def vehicle_rhs(x: State, u: Command, c: tuple[float, ...], acc: tuple[float, float, float], inertia: bool,
                kinematic: bool) -> State:
    """d state / dt under swing angles u, coefficients c (COEFFICIENTS) and disturbing
    angular accelerations acc about (x, y, z)."""
    phi, psi, theta, wx, wy, wz = x
    d_theta, d_psi, d_phi = u
    a0, a1, b, r1, rb, k, ex, ey, ez = c
    # Moment per unit inertia (paper eqs. 1-3 collapsed to the transfer functions),
    # plus any disturbing angular acceleration about each body axis.
    dwx = -r1 * wx + rb * d_phi + acc[0]
    dwy = -a0 * psi - a1 * wy + b * d_psi + acc[1]
    dwz = -a0 * theta - a1 * wz + b * d_theta + acc[2]
    if inertia:
        # Euler's equations with I = diag(I_x, I_c, I_c) (paper eqs. 26-28).
        dwy += k * wx * wz
        dwz -= k * wx * wy
    if not kinematic:
        return (wx, wy, wz, dwx, dwy, dwz)
    # Each sine and cosine once: they are most of a coupled step's time.
    sf, cf = math.sin(phi), math.cos(phi)
    sp, cp = math.sin(psi), math.cos(psi)
    if ex != 0.0 or ey != 0.0 or ez != 0.0:
        # w_r = w - L_bl w_E (paper eqs. 31-32), L_bl = R_x(phi) R_y(psi) R_z(theta):
        # launch_to_body_matrix written out; tests/test_vehicle.py checks the two agree.
        st, ct = math.sin(theta), math.cos(theta)
        wx -= cp * ct * ex + cp * st * ey - sp * ez
        wy -= (sf * sp * ct - cf * st) * ex + (sf * sp * st + cf * ct) * ey + sf * cp * ez
        wz -= (cf * sp * ct + sf * st) * ex + (cf * sp * st - sf * ct) * ey + cf * cp * ez
    d_phi_dt, d_psi_dt, d_theta_dt = euler_rates_of(sf, cf, sp, cp, wx, wy, wz)
    return (d_phi_dt, d_psi_dt, d_theta_dt, dwx, dwy, dwz)


@kernel
def shifted(x: tuple[float, ...], k: tuple[float, ...], h: float) -> State:
    """x + h k for 6-vectors."""
    return (x[0] + h * k[0], x[1] + h * k[1], x[2] + h * k[2], x[3] + h * k[3], x[4] + h * k[4], x[5] + h * k[5])


@kernel
def rk4_weighted(x: float, k1: float, k2: float, k3: float, k4: float, h6: float) -> float:
    """x + h/6 (k1 + 2 (k2 + k3) + k4), h6 = h / 6: the classical RK4 update of one number."""
    return x + h6 * (k1 + 2.0 * (k2 + k3) + k4)


@kernel
def rk4_combined(x: State, k1: State, k2: State, k3: State, k4: State, h6: float) -> State:
    """The RK4 update of a state from its four stages' derivatives."""
    return (rk4_weighted(x[0], k1[0], k2[0], k3[0], k4[0], h6), rk4_weighted(x[1], k1[1], k2[1], k3[1], k4[1], h6),
            rk4_weighted(x[2], k1[2], k2[2], k3[2], k4[2], h6), rk4_weighted(x[3], k1[3], k2[3], k3[3], k4[3], h6),
            rk4_weighted(x[4], k1[4], k2[4], k3[4], k4[4], h6), rk4_weighted(x[5], k1[5], k2[5], k3[5], k4[5], h6))


@kernel
def vehicle_rk4(x: State, u: Command, h: float, c0: tuple[float, ...], cm: tuple[float, ...],
                c1: tuple[float, ...], acc0: tuple[float, float, float], accm: tuple[float, float, float],
                acc1: tuple[float, float, float], inertia: bool, kinematic: bool) -> State:
    """One classical RK4 step with u held, the coefficients and accelerations given at the
    beginning (c0, acc0), middle and end of the step."""
    h2 = 0.5 * h
    a = vehicle_rhs(x, u, c0, acc0, inertia, kinematic)
    b = vehicle_rhs(shifted(x, a, h2), u, cm, accm, inertia, kinematic)
    c = vehicle_rhs(shifted(x, b, h2), u, cm, accm, inertia, kinematic)
    d = vehicle_rhs(shifted(x, c, h), u, c1, acc1, inertia, kinematic)
    return rk4_combined(x, a, b, c, d, h / 6.0)


@kernel
def in_domain(x: State) -> bool:
    """Finite, and |psi| within MAX_ABS_PSI_RAD (the Euler kinematics divide by cos psi)."""
    for value in x:
        if not math.isfinite(value):
            return False
    return abs(x[PSI]) <= MAX_ABS_PSI_RAD


def check_domain(state: State) -> None:
    """Raise ModelDomainError if the state is outside the model's domain."""
    if in_domain(state):
        return
    for value in state:
        if not math.isfinite(value):
            raise ModelDomainError(f"non-finite state {state!r}")
    raise ModelDomainError(
        f"|psi| = {abs(state[PSI]):.3f} rad exceeds {MAX_ABS_PSI_RAD:.3f} rad:"
        " Euler kinematics singular (cos psi -> 0)"
    )
