"""The vehicle linearised for the margins, frozen in time: the rigid body at the commanded attitude
with zero body rates (the inertia coupling's rate products vanish there; the kinematic coupling
leaves the Euler-rate matrix of the commanded roll and yaw; the earth-rate terms, of order 1e-4
1/s, are left out), the servo (first or second order) and the structure's modes, with the
coefficients of one schedule point; then discretised at the scenario's rate under a zero-order
hold, the modelled command delay exact (its whole periods as z^-n, its fraction by the modified
hold), the actuator's and the sensors' delays whole periods. tests/test_linear_model.py ties A, B
and C to the Jacobians of the kernels the plant flies, on every preset."""

from __future__ import annotations

import math

import numpy as np

from hil.margins.extra import MarginsError, scipy_module
from plant_server.flex import BENDING, SLOSH, rows_at
from plant_server.scenario import Scenario
from plant_server.vehicle import MAX_ABS_PSI_RAD, moment_coefficients
from rig_support.axes import PHI, PITCH, PSI, RATE_OF, ROLL, THETA, W_X, W_Y, W_Z, YAW

# A delay of exactly n periods, less its rounding, is n whole periods and no fraction.
WHOLE_PERIODS_SLACK = 1e-12
NO_FRACTION_S = 1e-15


def coefficients(scenario: Scenario, time_s: float) -> tuple[float, float, float, float, float]:
    """(a0, a1, b, r1, rb) at run time `time_s`."""
    if scenario.schedule is None:
        return moment_coefficients(scenario.vehicle)
    return scenario.schedule.coefficients(scenario.vehicle, time_s)


def continuous_plant(scenario: Scenario, time_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C): states phi, psi, theta, w_x, w_y, w_z, then the servo's (first order: three
    positions; second order: three positions, three velocities), then two per structural mode
    (`with_structure`); inputs the swing commands (delta_theta, delta_psi, delta_phi); outputs the
    sensed angles (theta, psi, phi)."""
    a0, a1, b, r1, rb = coefficients(scenario, time_s)
    phi, psi = (scenario.command.roll_rad, scenario.command.yaw_rad) if scenario.coupling.kinematic else (0.0, 0.0)
    if abs(psi) > MAX_ABS_PSI_RAD:  # the plant's own domain: margins of a trim it cannot fly mean nothing
        raise MarginsError(f"the commanded yaw {psi:g} rad is beyond the model's domain (|psi| <= "
                           f"{math.degrees(MAX_ABS_PSI_RAD):g} deg, where the Euler kinematics stay well conditioned)")
    sf, cf, tp, cp = math.sin(phi), math.cos(phi), math.tan(psi), math.cos(psi)
    kin = np.array([[1.0, tp * sf, tp * cf], [0.0, cf, -sf], [0.0, sf / cp, cf / cp]])  # angle rates from w
    a = np.zeros((6, 6))
    a[:3, 3:] = kin
    a[W_X, W_X] = -r1
    a[W_Y, PSI], a[W_Y, W_Y] = -a0, -a1
    a[W_Z, THETA], a[W_Z, W_Z] = -a0, -a1
    bd = np.zeros((6, 3))  # each channel's deflection turns its own body rate
    bd[W_Z, PITCH], bd[W_Y, YAW], bd[W_X, ROLL] = b, b, rb
    c = np.zeros((3, 6))
    c[PITCH, THETA], c[YAW, PSI], c[ROLL, PHI] = 1.0, 1.0, 1.0
    act = scenario.actuator
    if act.servo == "ideal":
        return with_structure(scenario, a, bd, c, np.zeros((3, 6)), np.eye(3), time_s)
    if act.servo == "first_order":
        tau = act.servo_time_constant_s
        n = 6 + 3
        big = np.zeros((n, n))
        big[:6, :6] = a
        big[:6, 6:] = bd
        big[6:, 6:] = -np.eye(3) / tau
        bb = np.zeros((n, 3))
        bb[6:, :] = np.eye(3) / tau
        return with_structure(scenario, big, bb, np.hstack([c, np.zeros((3, 3))]), np.eye(n)[6:9], np.zeros((3, 3)),
                              time_s)
    wn, zeta = act.servo_natural_frequency_rad_s, act.servo_damping_ratio
    n = 6 + 6  # position, velocity per channel
    big = np.zeros((n, n))
    big[:6, :6] = a
    big[:6, 6:9] = bd
    big[6:9, 9:12] = np.eye(3)
    big[9:12, 6:9] = -wn * wn * np.eye(3)
    big[9:12, 9:12] = -2.0 * zeta * wn * np.eye(3)
    bb = np.zeros((n, 3))
    bb[9:12, :] = wn * wn * np.eye(3)
    return with_structure(scenario, big, bb, np.hstack([c, np.zeros((3, 6))]), np.eye(n)[6:9], np.zeros((3, 3)),
                          time_s)


def with_structure(scenario: Scenario, a: np.ndarray, b: np.ndarray, c: np.ndarray, swing_x: np.ndarray,
                   swing_u: np.ndarray, time_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) with the bending and slosh modes' states appended (plant_server/flex.py), two per
    mode: bending driven by the achieved swing (swing_x x + swing_u u), read by the sensors
    through its slope; slosh driven by the body's angular acceleration and pushing back on it."""
    modes = rows_at(scenario.structure, scenario.schedule, time_s)
    if not len(modes):
        return a, b, c
    n0 = a.shape[0]
    n = n0 + 2 * len(modes)
    big = np.zeros((n, n))
    big[:n0, :n0] = a
    bb = np.zeros((n, 3))
    bb[:n0] = b
    cc = np.zeros((3, n))
    cc[:, :n0] = c
    rate_row = RATE_OF  # the body rate each channel's mode feels
    for j, (channel, kind, w, _, gain, _) in enumerate(modes):
        e = n0 + 2 * j
        if kind == SLOSH:
            big[rate_row[int(channel)], e] += gain * w * w
    for j, (channel, kind, w, zeta, gain, slope) in enumerate(modes):
        e, v, ch = n0 + 2 * j, n0 + 2 * j + 1, int(channel)  # pitch: swing 0, angle row 0; yaw: 1, 1
        big[e, v] = 1.0
        if kind == BENDING:
            big[v, :n0] += gain * swing_x[ch]
            bb[v] += gain * swing_u[ch]
            cc[ch, e] += slope
        else:
            big[v] -= big[rate_row[ch]]
            bb[v] -= bb[rate_row[ch]]
        big[v, e] -= w * w
        big[v, v] -= 2.0 * zeta * w
    return big, bb, cc


def _hold_integrals(a: np.ndarray, b: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A tau}, int_0^tau e^{A s} ds B)."""
    expm = scipy_module("linalg").expm
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a * tau
    big[:n, n:] = b * tau
    e = expm(big)
    return e[:n, :n], e[:n, n:]


def discrete_plant(a: np.ndarray, b: np.ndarray, c: np.ndarray, period_s: float,
                   input_delay_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Zero-order hold with an input delay: (Ad, Bd, Cd, whole periods of it left as z^-n).
    The fraction f of a period: x+ = Phi x + G0 u[k] + G1 u[k-1] (the modified hold)."""
    whole = math.floor(input_delay_s / period_s + WHOLE_PERIODS_SLACK)
    frac = input_delay_s - whole * period_s
    if frac <= NO_FRACTION_S:
        phi, gamma = _hold_integrals(a, b, period_s)
        return phi, gamma, c, whole
    phi_rest, g0 = _hold_integrals(a, b, period_s - frac)
    phi_f, gf = _hold_integrals(a, b, frac)
    g1 = phi_rest @ gf
    phi = phi_rest @ phi_f
    n, m = b.shape
    ad = np.zeros((n + m, n + m))
    ad[:n, :n], ad[:n, n:] = phi, g1
    bd = np.vstack([g0, np.eye(m)])
    return ad, bd, np.hstack([c, np.zeros((c.shape[0], m))]), whole


def plant_delay_periods(scenario: Scenario) -> int:
    """Whole periods between a command and its action, and a sample and its measurement."""
    return scenario.actuator.delay_periods + (scenario.sensors.delay_periods if scenario.sensors.enabled else 0)


def plant_response(scenario: Scenario, w_rad_s: np.ndarray, time_s: float = 0.0,
                   command_delay_s: float | None = None) -> np.ndarray:
    """(nw, 3, 3): measured angles (theta, psi, phi) per swing command, at e^{i w T}."""
    period = 1.0 / scenario.rate_hz
    delay = scenario.command_delay.delay_s if command_delay_s is None else command_delay_s
    ad, bd, cd, whole = discrete_plant(*continuous_plant(scenario, time_s), period, delay)
    z = np.exp(1j * w_rad_s * period)
    resolvent = np.linalg.solve(z[:, None, None] * np.eye(ad.shape[0]) - ad, np.broadcast_to(bd, (len(z), *bd.shape)))
    return (cd @ resolvent) * (z ** -(whole + plant_delay_periods(scenario)))[:, None, None]


def schedule_points(scenario: Scenario) -> list[tuple[str, float]]:
    """(label, run time) of each frozen-time point: the schedule's, or the run's start."""
    s = scenario.schedule
    if s is None:
        return [("t = 0", 0.0)]
    return [(f"flight t = {t:g} s", t - s.start_time_s) for t in s.time_s]
