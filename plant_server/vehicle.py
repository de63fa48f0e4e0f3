"""Coupled 3-axis rigid-body attitude model of the paper's launch vehicle.

Pure code: state in, state out. No I/O, no clocks, no globals, so the offline
simulator, the real-time plant server and the tests all step the same function.

State tuple (SI units, radians):
    (phi_rad, psi_rad, theta_rad, w_x_rad_s, w_y_rad_s, w_z_rad_s)
    phi = roll, psi = yaw, theta = pitch; w_x, w_y, w_z body rates about the
    roll, yaw and pitch axes (paper section II).
Command tuple (swing angles, radians):
    (delta_theta_rad, delta_psi_rad, delta_phi_rad)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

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
    """Parameters and couplings; `rhs` is the state derivative built from them."""

    params: VehicleParams = VehicleParams()
    coupling: CouplingConfig = CouplingConfig()

    @property
    def earth_rate_launch(self) -> tuple[float, float, float]:
        if not (self.coupling.kinematic and self.coupling.earth_rotation):
            return (0.0, 0.0, 0.0)
        return earth_rate_launch_frame(self.coupling.launch_azimuth_rad, self.coupling.launch_latitude_rad)

    @cached_property
    def rhs(self) -> Rhs:
        return build_rhs(self)


# rhs(state, command[, a0, a1, b, r1, rb, acc_x, acc_y, acc_z]) -> d state / dt
Rhs = Callable[..., State]


def build_rhs(model: VehicleModel) -> Rhs:
    """The time derivative of the state under a held swing-angle command.

    Built once per model with every coefficient bound as a local: this runs four
    times per RK4 step, and attribute look-ups were a third of its cost.
    """
    p = model.params
    a0, a1, b = p.pitch_stiffness_per_s2, p.pitch_damping_per_s, p.pitch_control_per_s2
    r1, rb = p.roll_damping_per_s, p.roll_control_per_s2
    inertia = model.coupling.inertia
    kinematic = model.coupling.kinematic
    k = 1.0 - p.ix_over_ic
    ex, ey, ez = model.earth_rate_launch
    earth = bool(ex or ey or ez)
    sin, cos, tan = math.sin, math.cos, math.tan

    # The coefficients are defaults so a schedule can pass the ones of the moment (and a
    # disturbance its accelerations) while the frozen model pays nothing for them.
    def rhs(state: State, command: Command, a0: float = a0, a1: float = a1, b: float = b, r1: float = r1,
            rb: float = rb, acc_x: float = 0.0, acc_y: float = 0.0, acc_z: float = 0.0) -> State:
        phi, psi, theta, wx, wy, wz = state
        d_theta, d_psi, d_phi = command
        # Moment per unit inertia (paper eqs. 1-3 collapsed to the transfer functions),
        # plus any disturbing angular acceleration about each body axis.
        dwx = -r1 * wx + rb * d_phi + acc_x
        dwy = -a0 * psi - a1 * wy + b * d_psi + acc_y
        dwz = -a0 * theta - a1 * wz + b * d_theta + acc_z
        if inertia:
            # Euler's equations with I = diag(I_x, I_c, I_c) (paper eqs. 26-28).
            dwy += k * wx * wz
            dwz -= k * wx * wy
        if not kinematic:
            return (wx, wy, wz, dwx, dwy, dwz)
        sf, cf = sin(phi), cos(phi)
        if earth:
            # w_r = w - L_bl w_E (paper eqs. 31-32), L_bl = R_x(phi) R_y(psi) R_z(theta):
            # launch_to_body_matrix inlined (calling it cost 25 % of the loop);
            # tests/test_vehicle.py checks the two agree.
            sp, cp = sin(psi), cos(psi)
            st, ct = sin(theta), cos(theta)
            wx -= cp * ct * ex + cp * st * ey - sp * ez
            wy -= (sf * sp * ct - cf * st) * ex + (sf * sp * st + cf * ct) * ey + sf * cp * ez
            wz -= (cf * sp * ct + sf * st) * ex + (cf * sp * st - sf * ct) * ey + cf * cp * ez
        along = wy * sf + wz * cf
        # Paper eq. 33: these Euler-angle rates replace theta' = w_z, psi' = w_y,
        # phi' = w_x (reading "theta' = theta' + theta_k" literally would count
        # the pitch rate twice).
        return (wx + tan(psi) * along, wy * cf - wz * sf, along / cos(psi), dwx, dwy, dwz)

    return rhs


def check_domain(state: State) -> None:
    """Raise ModelDomainError if the state is outside the model's domain."""
    for value in state:
        if not math.isfinite(value):
            raise ModelDomainError(f"non-finite state {state!r}")
    if abs(state[1]) > MAX_ABS_PSI_RAD:
        raise ModelDomainError(
            f"|psi| = {abs(state[1]):.3f} rad exceeds {MAX_ABS_PSI_RAD:.3f} rad:"
            " Euler kinematics singular (cos psi -> 0)"
        )


def rk4_step(rhs: Rhs, state: State, command: Command, dt_s: float) -> State:
    """One classical fixed-step RK4 step with the command held (zero-order hold)."""
    return rk4_step_staged(rhs, state, command, dt_s, (), (), ())


def rk4_step_staged(rhs: Rhs, state: State, command: Command, dt_s: float, start: tuple[float, ...],
                    middle: tuple[float, ...], end: tuple[float, ...]) -> State:
    """RK4 with the rhs's extra arguments (scheduled coefficients, disturbing accelerations)
    given at the beginning, middle and end of the step."""
    h, h2 = dt_s, 0.5 * dt_s
    x0, x1, x2, x3, x4, x5 = state
    a = rhs(state, command, *start)
    b = rhs((x0 + h2 * a[0], x1 + h2 * a[1], x2 + h2 * a[2], x3 + h2 * a[3], x4 + h2 * a[4], x5 + h2 * a[5]), command,
            *middle)
    c = rhs((x0 + h2 * b[0], x1 + h2 * b[1], x2 + h2 * b[2], x3 + h2 * b[3], x4 + h2 * b[4], x5 + h2 * b[5]), command,
            *middle)
    d = rhs((x0 + h * c[0], x1 + h * c[1], x2 + h * c[2], x3 + h * c[3], x4 + h * c[4], x5 + h * c[5]), command, *end)
    h6 = h / 6.0
    return (
        x0 + h6 * (a[0] + 2.0 * (b[0] + c[0]) + d[0]),
        x1 + h6 * (a[1] + 2.0 * (b[1] + c[1]) + d[1]),
        x2 + h6 * (a[2] + 2.0 * (b[2] + c[2]) + d[2]),
        x3 + h6 * (a[3] + 2.0 * (b[3] + c[3]) + d[3]),
        x4 + h6 * (a[4] + 2.0 * (b[4] + c[4]) + d[4]),
        x5 + h6 * (a[5] + 2.0 * (b[5] + c[5]) + d[5]),
    )


def advance(model: VehicleModel, state: State, command: Command, period_s: float, substeps: int = 1) -> State:
    """Advance one control period with `substeps` RK4 steps under the held command.

    Raises ModelDomainError if the result is outside the model's domain.
    """
    rhs = model.rhs
    h = period_s / substeps
    for _ in range(substeps):
        state = _rk4_frozen(rhs, state, command, h)
    check_domain(state)
    return state


def _rk4_frozen(rhs: Rhs, state: State, command: Command, dt_s: float) -> State:
    """rk4_step_staged with no extra arguments, spelled out: the paper's loop runs this
    once a period, and passing empty argument tuples cost it 5 % (hil bench sim).
    tests/test_vehicle.py checks the two give the same bits."""
    h, h2 = dt_s, 0.5 * dt_s
    x0, x1, x2, x3, x4, x5 = state
    a = rhs(state, command)
    b = rhs((x0 + h2 * a[0], x1 + h2 * a[1], x2 + h2 * a[2], x3 + h2 * a[3], x4 + h2 * a[4], x5 + h2 * a[5]), command)
    c = rhs((x0 + h2 * b[0], x1 + h2 * b[1], x2 + h2 * b[2], x3 + h2 * b[3], x4 + h2 * b[4], x5 + h2 * b[5]), command)
    d = rhs((x0 + h * c[0], x1 + h * c[1], x2 + h * c[2], x3 + h * c[3], x4 + h * c[4], x5 + h * c[5]), command)
    h6 = h / 6.0
    return (
        x0 + h6 * (a[0] + 2.0 * (b[0] + c[0]) + d[0]),
        x1 + h6 * (a[1] + 2.0 * (b[1] + c[1]) + d[1]),
        x2 + h6 * (a[2] + 2.0 * (b[2] + c[2]) + d[2]),
        x3 + h6 * (a[3] + 2.0 * (b[3] + c[3]) + d[3]),
        x4 + h6 * (a[4] + 2.0 * (b[4] + c[4]) + d[4]),
        x5 + h6 * (a[5] + 2.0 * (b[5] + c[5]) + d[5]),
    )
