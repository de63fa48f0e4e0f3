"""Stability margins of each channel's loop, the way launch-vehicle GNC qualifies an autopilot.

Frozen time: the vehicle is linearised at the commanded attitude with zero body rates (the
inertia coupling's rate products vanish there; the kinematic coupling leaves the Euler-rate
matrix of the commanded roll and yaw; the earth-rate terms, of order 1e-4 1/s, are left out),
with the coefficients of one schedule point. Discrete time at the scenario's rate: the servo
(first or second order) is integrated with the vehicle under a zero-order hold; the modelled
command delay enters exactly (its whole periods as z^-n, its fraction by the modified hold);
the actuator's and the sensors' delays are whole periods. The controller is as implemented:
the PD's backward-difference derivative and its backward-Euler filter; the fuzzy PD by its
small-signal gain, the limit of its describing function as the amplitude goes to zero (with
the axis-slope linearisation beside it), or at a given amplitude. Each channel's loop is broken
at its swing command with the other two closed (launch-vehicle practice). Left out of the
small-signal loop, and said so in every report: the servo's rate limit, dead band and
position stop (no small-signal gain), an integrated attitude (taken as measured), disturbances.

python-control does the linear algebra: `stability_margins` on the loop's frequency response,
`disk_margins` where the loop is a transfer function. It is the `[analysis]` extra.
"""

from __future__ import annotations

import functools
import itertools
import math
import warnings
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from autopilot.filters import response as filter_response
from autopilot.fuzzy import TABLE_I, fuzzy_surface, surface_values
from hil.margins.modes import binding_delay_margin_ms, mode_margins, rigid, structure_modes
from plant_server.flex import BENDING, SLOSH, rows_at
from plant_server.scenario import Scenario
from plant_server.sensors import SensorConfig
from plant_server.vehicle import moment_coefficients
from rig_support.axes import ANGLE_OF, CHANNELS, PHI, PITCH, PSI, RATE_OF, ROLL, THETA, W_X, W_Y, W_Z, YAW

N_FREQUENCIES = 4000
LEFT_OUT = ("servo rate limit, dead band and position stop (no small-signal gain)",
            "an integrated attitude (taken as measured)", "disturbances and sensor noise",
            "earth-rate terms (of order 1e-4 1/s)")
SMALL_AMPLITUDE = 1e-6  # of the universe: the describing function's small-signal limit
DF_POINTS = 2048  # samples of one period for the describing function's first harmonic


class MarginsError(ValueError):
    """The loop cannot be analysed as asked (one line)."""


def _control() -> Any:
    try:
        import control
    except ImportError:
        raise MarginsError("hil margins needs python-control: pip install -e '.[analysis]'") from None
    return control


# -- the plant ---------------------------------------------------------------------------------
def coefficients(scenario: Scenario, time_s: float) -> tuple[float, float, float, float, float]:
    """(a0, a1, b, r1, rb) at run time `time_s`."""
    if scenario.schedule is None:
        return moment_coefficients(scenario.vehicle)
    return scenario.schedule.coefficients(scenario.vehicle, time_s)


def continuous_plant(scenario: Scenario, time_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C): states phi, psi, theta, w_x, w_y, w_z (+ servo states), inputs the swing
    commands (delta_theta, delta_psi, delta_phi), outputs the measured angles (theta, psi, phi)."""
    a0, a1, b, r1, rb = coefficients(scenario, time_s)
    phi, psi = (scenario.command.roll_rad, scenario.command.yaw_rad) if scenario.coupling.kinematic else (0.0, 0.0)
    if abs(math.cos(psi)) < 1e-3:
        raise MarginsError(f"the commanded yaw {psi:g} rad puts the Euler kinematics at their singularity")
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
    try:
        from scipy.linalg import expm
    except ImportError:
        raise MarginsError("hil margins needs scipy: pip install -e '.[analysis]'") from None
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
    whole = math.floor(input_delay_s / period_s + 1e-12)
    frac = input_delay_s - whole * period_s
    if frac <= 1e-15:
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


# -- the controllers -----------------------------------------------------------------------------
def derivative_response(w_rad_s: np.ndarray, period_s: float) -> np.ndarray:
    """The backward difference (1 - z^-1) / T."""
    return (1.0 - np.exp(-1j * w_rad_s * period_s)) / period_s


def pd_response(config: AutopilotConfig, w_rad_s: np.ndarray, period_s: float) -> np.ndarray:
    """C(e^{iwT}) with u = -C y (small signal: the reference is constant, so derivative on the
    error and on the measurement are the same loop)."""
    g = config.pd_gains
    d = derivative_response(w_rad_s, period_s)
    if g.derivative_filter_tau_s > 0.0:
        alpha = period_s / (g.derivative_filter_tau_s + period_s)
        d = d * alpha / (1.0 - (1.0 - alpha) * np.exp(-1j * w_rad_s * period_s))
    return g.kp + g.kd_s * d


def fuzzy_axis_slopes(config: AutopilotConfig) -> tuple[float, float]:
    """(dF/de at de = 0, dF/dde at e = 0) at the origin, TABLE I as printed."""
    lay = config.fuzzy_layout
    he = SMALL_AMPLITUDE * max(abs(c) for c in lay.error_centers_rad)
    hd = SMALL_AMPLITUDE * max(abs(c) for c in lay.error_rate_centers_rad_s)
    f = lambda e, de: fuzzy_surface(lay, TABLE_I, e, de)  # noqa: E731
    return (f(he, 0.0) - f(-he, 0.0)) / (2 * he), (f(0.0, hd) - f(0.0, -hd)) / (2 * hd)


def describing_function(config: AutopilotConfig, amplitude_rad: float, w_rad_s: np.ndarray,
                        period_s: float) -> np.ndarray:
    """N(A, w): the first harmonic of F(e, de) over e for e = A sin(wt) and de its backward
    difference (amplitude A |D|, phase arg D), as the controller sees it. Complex, per w."""
    lay = config.fuzzy_layout
    theta = np.arange(DF_POINTS) * (2 * math.pi / DF_POINTS)
    s, c = np.sin(theta), np.cos(theta)
    d = np.atleast_1d(derivative_response(w_rad_s, period_s))
    # One row of DF_POINTS samples per frequency, evaluated in one call.
    e = np.tile(amplitude_rad * s, len(d))
    de = (amplitude_rad * np.abs(d)[:, None] * np.sin(theta + np.angle(d)[:, None])).ravel()
    f = np.empty(e.size)
    surface_values(lay.error_centers_rad, lay.error_rate_centers_rad_s, TABLE_I, e, de, f)
    f = f.reshape(len(d), DF_POINTS)
    return (np.mean(f * s, axis=1) * 2 + 1j * np.mean(f * c, axis=1) * 2) / amplitude_rad


def controller_response(config: AutopilotConfig, w_rad_s: np.ndarray, period_s: float,
                        fuzzy_model: str = "describing", amplitude_rad: float | None = None) -> np.ndarray:
    """C(e^{iwT}) with u = -C y. The fuzzy PD is fed e = angle - reference, so C = -N."""
    if config.controller == "pd":
        return pd_response(config, w_rad_s, period_s)
    if fuzzy_model == "slopes":
        ge, gd = fuzzy_axis_slopes(config)
        return -(ge + gd * derivative_response(w_rad_s, period_s))
    lay = config.fuzzy_layout
    a = amplitude_rad if amplitude_rad is not None else SMALL_AMPLITUDE * max(abs(x) for x in lay.error_centers_rad)
    coarse, n = _coarse_df(config, a, float(w_rad_s[0]), float(w_rad_s[-1]), period_s)
    return -(np.interp(w_rad_s, coarse, n.real) + 1j * np.interp(w_rad_s, coarse, n.imag))


@functools.lru_cache(maxsize=64)
def _coarse_df(config: AutopilotConfig, amplitude_rad: float, w_lo: float, w_hi: float,
               period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The describing function on 160 frequencies, interpolated between (it is smooth in w);
    cached, since a campaign asks for the same layout case after case."""
    coarse = np.logspace(math.log10(w_lo), math.log10(w_hi), 160)
    return coarse, describing_function(config, amplitude_rad, coarse, period_s)


# -- loops and margins -----------------------------------------------------------------------------
def frequency_grid(period_s: float, n: int = N_FREQUENCIES) -> np.ndarray:
    return np.logspace(-2, math.log10(0.999 * math.pi / period_s), n)


MODE_POINTS = 201  # per structural mode, across +/- 20 half-power bandwidths of its resonance


def structure_grid(scenario: Scenario, w_rad_s: np.ndarray) -> np.ndarray:
    """The grid with each lightly damped mode's resonance sampled densely (a log grid puts
    two or three points across a 0.5 %-damped peak and misses its height)."""
    dense = [w_rad_s]
    points = [t for _, t in schedule_points(scenario)] if scenario.schedule and scenario.schedule.mode_values else [0.0]
    rows = np.vstack([rows_at(scenario.structure, scenario.schedule, t) for t in points])
    for _, kind, wm, zeta, gain, _ in rows:
        # A slosh mass's resonance with the body sits near w sqrt(1 + mu): the band spans both.
        top = wm * math.sqrt(1.0 + gain) if kind == SLOSH else wm
        lo, hi = max(wm - 20.0 * max(zeta, 1e-4) * wm, w_rad_s[0]), min(top + 20.0 * max(zeta, 1e-4) * top, w_rad_s[-1])
        if hi > lo:  # a mode above the grid (at or past Nyquist) has no band to sample
            dense.append(np.linspace(lo, hi, MODE_POINTS))
    return np.unique(np.concatenate(dense)) if len(dense) > 1 else w_rad_s


def broken_loop(p: np.ndarray, c: np.ndarray, channel: int) -> np.ndarray:
    """L_i(w): channel i broken at its command, the other two closed (u_j = -C_j y_j). c is one
    controller for every channel (nw,) or one per channel (nw, 3)."""
    per_channel = c if c.ndim == 2 else np.repeat(c[:, None], 3, axis=1)
    others = np.ones(3)
    others[channel] = 0.0
    kd = per_channel * others  # (nw, 3): the diagonal of the other loops' controllers
    closed = np.linalg.solve(np.eye(3) + p * kd[:, None, :], p)
    return per_channel[:, channel] * closed[:, channel, channel]


def filtered_controllers(config: AutopilotConfig, c: np.ndarray, w_rad_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """(nw, 3): each channel's controller after its structural filter (or c itself, (nw,),
    without filters)."""
    if not config.filters.active:
        return c
    sos = config.filters.design(rate_hz)
    return np.stack([c * filter_response(sos[i], w_rad_s, rate_hz) for i in range(3)], axis=1)


def disk_margin(loop: np.ndarray) -> float:
    """The balanced (skew 0) SISO disk margin alpha = 1 / max |S - 1/2|, S = 1 / (1 + L)."""
    s = 1.0 / (1.0 + loop)
    return float(1.0 / np.max(np.abs(s - 0.5)))


@dataclass
class Margins:
    gm_db: float | None  # None: no phase crossover (infinite)
    gm_w_rad_s: float | None
    pm_deg: float | None  # None: no gain crossover
    pc_w_rad_s: float | None
    dm_ms: float | None  # None: the small-signal loop is unstable (or has no crossover)
    disk_alpha: float | None
    disk_gm_db: float | None
    disk_pm_deg: float | None

    def as_dict(self) -> dict[str, Any]:
        return dict(vars(self))


def margins_of(loop: np.ndarray, w_rad_s: np.ndarray) -> Margins:
    """Gain, phase, delay and disk margins of a loop's frequency response (python-control)."""
    control = _control()
    with warnings.catch_warnings():  # its note that it computes from the frequency response: we gave one
        warnings.simplefilter("ignore", UserWarning)
        gm, pm, _, wpc, wgc, _ = control.stability_margins(control.frd(loop, w_rad_s), returnall=True)
    gm, pm, wpc, wgc = map(np.atleast_1d, (gm, pm, wpc, wgc))
    # The smallest of each over all crossings; the delay margin over every gain crossover.
    gm_db = wgm = None
    if gm.size and np.isfinite(gm).any():
        i = int(np.nanargmin(np.where(np.isfinite(gm), np.abs(20 * np.log10(gm)), np.inf)))
        gm_db, wgm = float(20 * math.log10(gm[i])), float(wpc[i])
    pm_deg = wpm = dm_ms = None
    if pm.size and np.isfinite(pm).any():
        i = int(np.nanargmin(pm))
        pm_deg, wpm = float(pm[i]), float(wgc[i])
        delays = [math.radians(p) / w for p, w in zip(pm, wgc) if np.isfinite(p) and w > 0]
        dm_ms = 1e3 * float(min(delays)) if delays else None
    alpha = disk_margin(loop)
    if not (pm_deg is not None and pm_deg > 0 and (gm_db is None or gm_db > 0)):
        return Margins(gm_db, wgm, pm_deg, wpm, None, None, None, None)  # no margins: the loop is unstable
    if alpha < 2.0:
        dgm = 20 * math.log10((1 + alpha / 2) / (1 - alpha / 2))
        dpm = math.degrees(2 * math.atan(alpha / 2))
    else:
        dgm, dpm = math.inf, 90.0
    return Margins(gm_db, wgm, pm_deg, wpm, dm_ms, alpha, dgm, dpm)


def closed_loop_spectral_radius(scenario: Scenario, config: AutopilotConfig, time_s: float = 0.0,
                                gain: float = 1.0, extra_delay_periods: int = 0,
                                command_delay_s: float | None = None) -> float:
    """Largest |pole| of the three loops closed (PD, or the fuzzy PD's axis slopes): < 1 is stable."""
    return float(np.max(np.abs(closed_loop_poles(scenario, config, time_s, gain, extra_delay_periods,
                                                 command_delay_s))))


def _filter_state_space(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(A, B, C, D) of a cascade of sections (b0, b1, b2, a1, a2): the product's polynomials."""
    from scipy.signal import tf2ss

    num, den = np.array([1.0]), np.array([1.0])
    for b0, b1, b2, a1, a2 in sos:
        num, den = np.convolve(num, [b0, b1, b2]), np.convolve(den, [1.0, a1, a2])
    a, b, c, d = tf2ss(num, den)
    return a, b[:, 0], c[0], float(d[0, 0])


def closed_loop_poles(scenario: Scenario, config: AutopilotConfig, time_s: float = 0.0, gain: float = 1.0,
                      extra_delay_periods: int = 0, command_delay_s: float | None = None) -> np.ndarray:
    """Every pole of the three loops closed, by brute-force state-space assembly: the plant
    (bending and slosh included), the delays, the structural filters and the PD (or the fuzzy
    PD's axis slopes)."""
    period = 1.0 / scenario.rate_hz
    delay = scenario.command_delay.delay_s if command_delay_s is None else command_delay_s
    ad, bd, cd, whole = discrete_plant(*continuous_plant(scenario, time_s), period, delay)
    nd = whole + plant_delay_periods(scenario) + extra_delay_periods
    if config.controller == "pd":
        g = config.pd_gains
        kp, kd, tau = g.kp, g.kd_s, g.derivative_filter_tau_s
    else:  # u = F(y, D y) ~ ge y + gd D y: the PD form's gains are their negatives
        ge, gd = fuzzy_axis_slopes(config)
        kp, kd, tau = -ge, -gd, 0.0
    kp, kd = kp * gain, kd * gain
    alpha = period / (tau + period) if tau > 0 else 1.0
    n = ad.shape[0]
    filters = [_filter_state_space(sos) for sos in config.filters.design(scenario.rate_hz)] \
        if config.filters.active else []
    widths = [f[0].shape[0] for f in filters] or [0, 0, 0]
    # States: plant (n), per channel a delay line (nd) of commands, the previous (filtered)
    # measurement, the derivative filter (when tau > 0), and the structural filters.
    line = n
    prev = n + 3 * nd
    filt = prev + 3
    structural = filt + (3 if tau > 0 else 0)
    m = structural + sum(widths)
    big = np.zeros((m, m))
    big[:n, :n] = ad
    starts = [structural + sum(widths[:i]) for i in range(3)]

    def measured_row(i: int) -> np.ndarray:
        """The angle the controller reads, as a row over the state (after the channel's filter)."""
        row = np.zeros(m)
        if not filters:
            row[:n] = cd[i]
            return row
        _, _, cf, df = filters[i]
        row[:n] = df * cd[i]
        row[starts[i]:starts[i] + widths[i]] = cf
        return row

    def command_row(i: int) -> np.ndarray:
        """u_i[k] = -(kp y + kd F D y) as a row over the state."""
        y = measured_row(i)
        row = np.zeros(m)
        if tau > 0:
            # f[k] = (1 - alpha) f[k-1] + alpha (y[k] - y[k-1]) / T; u = -(kp y + kd f[k])
            row -= kp * y + kd * alpha * y / period
            row[prev + i] += kd * alpha / period
            row[filt + i] -= kd * (1 - alpha)
        else:
            row -= (kp + kd / period) * y
            row[prev + i] += kd / period
        return row

    for i in range(3):
        u = command_row(i)
        y = measured_row(i)
        if nd == 0:
            big[:n] += np.outer(bd[:, i], u)
        else:
            big[line + i * nd] = u  # the newest command enters its delay line
            for j in range(1, nd):
                big[line + i * nd + j, line + i * nd + j - 1] = 1.0
            big[:n, line + i * nd + nd - 1] += bd[:, i]
        big[prev + i] = y
        if tau > 0:
            big[filt + i] = alpha * y / period
            big[filt + i, prev + i] -= alpha / period
            big[filt + i, filt + i] += 1 - alpha
        if filters:
            af, bf, _, _ = filters[i]
            rows = slice(starts[i], starts[i] + widths[i])
            big[rows, starts[i]:starts[i] + widths[i]] = af
            big[rows, :n] += np.outer(bf, cd[i])
    return np.linalg.eigvals(big)


# -- the report --------------------------------------------------------------------------------------
def schedule_points(scenario: Scenario) -> list[tuple[str, float]]:
    """(label, run time) of each frozen-time point: the schedule's, or the run's start."""
    s = scenario.schedule
    if s is None:
        return [("t = 0", 0.0)]
    return [(f"flight t = {t:g} s", t - s.start_time_s) for t in s.time_s]


def check_analysable(scenario: Scenario) -> None:
    if all(v == 0.0 for v in scenario.command.as_tuple()):
        raise MarginsError(f"{scenario.source}: no step commanded: nothing to linearise about")
    if scenario.rate_hz < 10.0:
        raise MarginsError(f"{scenario.source}: {scenario.rate_hz:g} Hz is too low a rate for the model's "
                           "dynamics (about 6 rad/s): at least 10 Hz")


def analyse(scenario: Scenario, config: AutopilotConfig, command_delay_s: float | None = None,
            amplitude_rad: float | None = None, n_frequencies: int = N_FREQUENCIES,
            with_radius: bool = True) -> list[dict[str, Any]]:
    """One row per (schedule point, channel): margins of the broken loop, with the fuzzy
    PD's axis-slope linearisation beside its describing-function limit."""
    check_analysable(scenario)
    period = 1.0 / scenario.rate_hz
    w = structure_grid(scenario, frequency_grid(period, n_frequencies))
    c = filtered_controllers(config, controller_response(config, w, period, amplitude_rad=amplitude_rad), w,
                             scenario.rate_hz)
    c_slopes = filtered_controllers(config, controller_response(config, w, period, "slopes"), w, scenario.rate_hz) \
        if config.controller == "fuzzy" else None
    modes = structure_modes(scenario)
    rigid_scenario = rigid(scenario) if modes else scenario
    rows = []
    for label, t in schedule_points(scenario):
        modes = structure_modes(scenario, t)
        p = plant_response(rigid_scenario, w, t, command_delay_s)
        p_flex = plant_response(scenario, w, t, command_delay_s) if modes else p
        poles = closed_loop_poles(scenario, config, t, command_delay_s=command_delay_s) if with_radius else None
        rigid_poles = closed_loop_poles(rigid_scenario, config, t, command_delay_s=command_delay_s) \
            if with_radius and modes else None
        radius = None if poles is None else float(np.max(np.abs(poles)))
        for i, ch in enumerate(CHANNELS):
            row: dict[str, Any] = {"point": label, "time_s": t, "channel": ch, "controller": config.controller,
                                   **margins_of(broken_loop(p, c, i), w).as_dict(),
                                   "closed_loop_radius": radius, "stable": None if radius is None else radius < 1.0}
            if c_slopes is not None:
                row["slopes"] = margins_of(broken_loop(p, c_slopes, i), w).as_dict()
            if modes:
                loop = broken_loop(p_flex, c, i)
                row["modes"] = [{**mode, **mode_margins(loop, w, mode["frequency_rad_s"], poles, period, rigid_poles)}
                                for mode in modes if mode["channel"] == ch]
            rows.append(row)
    return rows


def loop_for_plot(scenario: Scenario, config: AutopilotConfig, channel: int,
                  time_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    period = 1.0 / scenario.rate_hz
    w = structure_grid(scenario, frequency_grid(period))
    c = filtered_controllers(config, controller_response(config, w, period), w, scenario.rate_hz)
    return w, broken_loop(plant_response(scenario, w, time_s), c, channel)


def with_gain(config: AutopilotConfig, gain: float) -> AutopilotConfig:
    """The PD with both gains scaled (the time-domain gain sweep)."""
    g = config.pd_gains
    return replace(config, pd_gains=replace(g, kp=g.kp * gain, kd_s=g.kd_s * gain))


# -- the nonlinear check ---------------------------------------------------------------------------
TIME_DOMAIN_LANES = 8
TIME_DOMAIN_ROUNDS = 3


EXCURSION_RAD = 2.0  # this far from the reference, a small-signal loop has already gone unstable


def _grows(angles: np.ndarray, channel: int, reference_rad: float) -> np.ndarray:
    """Per lane: the oscillation's envelope grows (the angle's step-to-step change over the
    last quarter of the run against the quarter before), the angle went more than
    EXCURSION_RAD from its reference (where a wrapped wire angle would bound it), or the lane
    left the model."""
    angle = angles[:, :, ANGLE_OF[channel]]
    with np.errstate(invalid="ignore"):
        away = np.nanmax(np.abs(angle - reference_rad), axis=0) > EXCURSION_RAD
    rate = np.abs(np.diff(angle, axis=0))
    n = len(rate)
    late, before = rate[3 * n // 4:].max(axis=0), rate[n // 2: 3 * n // 4].max(axis=0)
    floor = 1e-9 * np.nanmax(rate, axis=0)  # settled to rounding: not an oscillation
    return ~np.isfinite(late) | away | ((late > before) & (late > floor))


# A mode in a run without sensor noise grows when its RMS trends up at all (1/s). Not the rigid
# runs' -0.1 (hil/margins/rig.py): a phase-stabilised mode with little delay is stable but decays
# slowly (flexible-flight's first mode at 0.07 1/s with no command delay).
MODE_DECAYING_PER_S = 0.0


def clean(scenario: Scenario) -> Scenario:
    """The scenario as the boundary runs fly it (offline and in the rig): no disturbance, the
    sensors without noise or bias but with their delay (the margins count it: dropping it moved
    the boundary a period from the analysed one)."""
    delay = scenario.sensors.delay_periods if scenario.sensors.enabled else 0
    sensors = SensorConfig(enabled=True, delay_periods=delay) if delay else SensorConfig()
    return replace(scenario, sensors=sensors, disturbance=type(scenario.disturbance)())


def run_duration_s(rows: list[dict[str, Any]]) -> float:
    """Long enough to see the envelope: 40 periods of the slowest crossover, at least 4 s."""
    w = [r["pc_w_rad_s"] for r in rows if r.get("pc_w_rad_s")]
    return max(4.0, 40 * 2 * math.pi / min(w)) if w else 8.0


def boundary_run_s(scenario: Scenario, rows: list[dict[str, Any]]) -> float:
    """How long the runs around a margin fly (--time-domain, --rig): run_duration_s, and at least
    6 s with bending modes (a mode growing near its margin needs seconds to show)."""
    return max(run_duration_s(rows), 6.0) if scenario.structure.bending else run_duration_s(rows)


def time_domain(scenario: Scenario, config: AutopilotConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Fly the scenario offline (batch engine, one lane per trial) with the command delay
    raised, and (PD) the gains scaled with the swing limit lifted, until the envelope grows;
    the boundary is found by refining the bracket TIME_DOMAIN_ROUNDS times."""
    from hil.offline.batch import simulate_batch
    from plant_server.command_timing import CommandDelay

    excited = [i for i, v in enumerate(scenario.command.as_tuple()) if v != 0.0]
    bent = list(scenario.structure.bent_channels)
    duration = boundary_run_s(scenario, rows)
    base = replace(clean(scenario), duration_s=duration)

    def unstable(scenarios: list[Scenario], configs: list[AutopilotConfig]) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging lane overflows, and is judged so
            run = simulate_batch(scenarios, configs, keep_trajectories=True)
        out = np.array([bool(m["failed"]) for m in run.metrics])
        if bent:
            # The structure judged by its own growth (the runs have no sensor noise): the rigid
            # envelope rule reads the servo dead band's limit cycle on these presets as growth.
            for ch in bent:
                out |= np.array([m[f"{ch}.bending_growth_per_s"] is not None
                                 and m[f"{ch}.bending_growth_per_s"] >= MODE_DECAYING_PER_S for m in run.metrics])
            return out
        for i in excited:
            out |= _grows(run.angles, i, scenario.command.as_tuple()[i])
        return out

    def boundary(lo: float, hi: float, trial: Any, log: bool = False) -> tuple[float | None, float | None]:
        """(largest stable, smallest unstable) values found in [lo, hi]."""
        for _ in range(TIME_DOMAIN_ROUNDS):
            grid = np.geomspace(lo, hi, TIME_DOMAIN_LANES) if log else np.linspace(lo, hi, TIME_DOMAIN_LANES)
            bad = trial(grid)
            if not bad.any():
                return float(grid[-1]), None
            first = int(np.argmax(bad))
            if first == 0:
                return None, float(grid[0])
            lo, hi = float(grid[first - 1]), float(grid[first])
        return lo, hi

    dms = [dm for r in rows if (dm := binding_delay_margin_ms(r)) is not None
           and CHANNELS.index(r["channel"]) in excited]
    top_s = 3e-3 * max(dms) if dms else 0.05
    stable_d, unstable_d = boundary(0.0, top_s, lambda grid: unstable(
        [replace(base, command_delay=CommandDelay(float(d))) for d in grid], [config] * len(grid)))
    out: dict[str, Any] = {"run_s": duration, "delay_stable_ms": None if stable_d is None else 1e3 * stable_d,
                           "delay_unstable_ms": None if unstable_d is None else 1e3 * unstable_d,
                           "channels_judged": bent or [CHANNELS[i] for i in excited],
                           "judged_by": "the bending's growth as sensed" if bent else "the attitude's envelope"}
    if config.controller == "pd":
        gms = [r["gm_db"] for r in rows if r["gm_db"] is not None and CHANNELS.index(r["channel"]) in excited]
        top = 10 ** ((max(gms) + 6.0) / 20) if gms else 100.0
        lifted = base.with_swing_limit(math.inf)  # the 1 kHz kick reaches the 400 rad stop at 1.12x gain
        stable_g, unstable_g = boundary(1.0, top, lambda grid: unstable(
            [lifted] * len(grid), [with_gain(config, float(g)) for g in grid]), log=True)
        out |= {"gain_stable_db": None if stable_g is None else 20 * math.log10(stable_g),
                "gain_unstable_db": None if unstable_g is None else 20 * math.log10(unstable_g),
                "gain_sweep_note": "swing limit lifted for the gain sweep"}
    return out


# -- beyond small signal: the predicted limit cycle ------------------------------------------------------
DUAL_POINTS = 256  # samples of one period for the biased (dual-input) describing function


def dual_input_df(config: AutopilotConfig, bias_rad: float, amplitude_rad: float, w_rad_s: float,
                  period_s: float, limit_rad: float, rate_limit: float | None) -> tuple[float, complex]:
    """(mean, first harmonic / A) of the command the plant gets for e = e0 + A sin(wt): the
    surface, the stop (the autopilot clips to full scale) and the servo's rate limit in cascade."""
    lay = config.fuzzy_layout
    theta = np.arange(DUAL_POINTS) * (2 * math.pi / DUAL_POINTS)
    d = complex(derivative_response(np.array([w_rad_s]), period_s)[0])
    e = bias_rad + amplitude_rad * np.sin(theta)
    de = amplitude_rad * abs(d) * np.sin(theta + np.angle(d))
    u = np.clip([fuzzy_surface(lay, TABLE_I, a, b) for a, b in zip(e, de)], -limit_rad, limit_rad)
    if rate_limit is not None and np.max(np.abs(np.diff(np.append(u, u[0])))) * DUAL_POINTS * w_rad_s \
            / (2 * math.pi) > rate_limit:
        step = rate_limit * 2 * math.pi / (w_rad_s * DUAL_POINTS)
        y, out = float(u.mean()), np.empty(3 * DUAL_POINTS)
        for k in range(3 * DUAL_POINTS):
            y += min(step, max(-step, u[k % DUAL_POINTS] - y))
            out[k] = y
        u = out[-DUAL_POINTS:]
    first = complex(2 * np.mean(u * np.sin(theta)), 2 * np.mean(u * np.cos(theta))) / amplitude_rad
    return float(u.mean()), first


def limit_cycle(scenario: Scenario, config: AutopilotConfig, channel: int = 0) -> dict[str, Any]:
    """Harmonic balance of the fuzzy PD's channel (the others left open) about its trim: the
    error's mean e0 makes the command's mean hold the vehicle at reference + e0 (the stop makes
    the oscillation lopsided where the trim deflection is a good share of it), and the first
    harmonic balances the loop, N1(e0, A, w) P(w) = 1 (u = F(y - r): the loop is +N1 P). The
    stop and the rate limit are in the describing function. Per amplitude: the phase crossover
    and the loop gain there; `cycle`: (A, w, e0) of a stable limit cycle (the loop gain falls
    through 1 as A grows), else None and a `verdict`."""
    period = 1.0 / scenario.rate_hz
    t0 = schedule_points(scenario)[0][1]
    w = np.geomspace(2.0, min(200.0, 0.9 * math.pi / period), 36)
    p = plant_response(scenario, w, t0)[:, channel, channel]
    dc = float(plant_response(scenario, np.array([1e-7]), t0)[0, channel, channel].real)
    ref = scenario.command.as_tuple()[channel]
    limit, rate = scenario.swing_limit_rad, scenario.actuator.rate_limit_rad_s
    universe = max(abs(c) for c in config.fuzzy_layout.error_centers_rad)

    def trimmed(a: float, wk: float) -> tuple[float, complex]:
        """Bisect the bias so the mean command holds the mean attitude."""
        lo, hi = -universe, universe
        for _ in range(18):
            mid = 0.5 * (lo + hi)
            mean, _ = dual_input_df(config, mid, a, wk, period, limit, rate)
            # F falls with e: above the root the mean command is below what ref + e0 needs
            if mean - (ref + mid) / dc < 0:
                hi = mid
            else:
                lo = mid
        e0 = 0.5 * (lo + hi)
        return e0, dual_input_df(config, e0, a, wk, period, limit, rate)[1]

    found = []
    for a in np.geomspace(2e-3, 1.0, 18):
        balance, bias = [], []
        for wk, pk in zip(w, p):
            e0, n1 = trimmed(float(a), float(wk))
            balance.append(n1 * pk)
            bias.append(e0)
        for k in range(len(w) - 1):
            b0, b1 = balance[k], balance[k + 1]
            if np.sign(b0.imag) == np.sign(b1.imag):
                continue
            f = b0.imag / (b0.imag - b1.imag)
            at = b0 + f * (b1 - b0)
            if at.real > 0:  # phase 0, not the plant resonance's jump through 180 degrees
                found.append((float(a), float(w[k] + f * (w[k + 1] - w[k])), abs(at), bias[k]))
                break
    out: dict[str, Any] = {"balance": [{"amplitude_rad": a, "w_rad_s": wk, "loop_gain": float(g), "bias_rad": e0}
                                       for a, wk, g, e0 in found],
                           "note": "harmonic balance about the trim, one channel, the stop and the rate limit "
                                   "in the describing function"}
    for (a0, w0, g0, e0), (a1, w1, g1, _) in itertools.pairwise(found):
        if g0 >= 1.0 >= g1:  # the loop gain falls through 1 as the amplitude grows: a stable cycle
            f = math.log(g0) / (math.log(g0) - math.log(g1)) if g0 != g1 else 0.0
            wc = w0 + f * (w1 - w0)
            out["cycle"] = {"amplitude_rad": a0 * (a1 / a0) ** f, "w_rad_s": wc, "frequency_hz": wc / (2 * math.pi),
                            "bias_rad": e0}
            return out
    out["cycle"] = None
    if found and all(g > 1.0 for _, _, g, _ in found):
        out["verdict"] = (f"no stable limit cycle up to {found[-1][0]:g} rad: the loop gain at the phase crossover "
                          f"stays above 1 ({found[-1][2]:.2f} there), so the oscillation grows")
    return out


def simulated_oscillation(scenario: Scenario, config: AutopilotConfig, channel: int = 0,
                          duration_s: float = 30.0) -> dict[str, float]:
    """The offline simulation's oscillation on the channel over its second half: the
    frequency of its spectral peak and half its peak-to-peak."""
    from hil.offline.simulate import simulate

    tr = simulate(replace(scenario, duration_s=duration_s), config)
    x = tr.angle(CHANNELS[channel])[len(tr.t_s) // 2:]
    x = x - x.mean()
    spectrum = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    freqs = np.fft.rfftfreq(len(x), 1.0 / scenario.rate_hz)
    k = int(np.argmax(spectrum[1:])) + 1
    return {"frequency_hz": float(freqs[k]), "amplitude_rad": float((x.max() - x.min()) / 2), "run_s": duration_s}


# -- per campaign case ------------------------------------------------------------------------------------
CAMPAIGN_FREQUENCIES = 600


def case_margins(scenario: Scenario, config: AutopilotConfig) -> dict[str, float | None]:
    """`<channel>.gm_db`, `.pm_deg`, `.dm_ms` of one dispersed case: the tightest schedule point
    of each (None where the small-signal loop has no such margin), on a coarser grid. With a
    structure, `dm_ms` is the margin that binds (a phase-stabilised mode's where it is tighter;
    None with an unstable mode), the modes judged by the closed loop's poles."""
    try:
        check_analysable(scenario)
        rows = analyse(scenario, config, n_frequencies=CAMPAIGN_FREQUENCIES, with_radius=scenario.structure.active)
    except (MarginsError, np.linalg.LinAlgError, ValueError):
        return {f"{ch}.{k}": None for ch in CHANNELS for k in ("gm_db", "pm_deg", "dm_ms")}
    out: dict[str, float | None] = {}
    for ch in CHANNELS:
        for key in ("gm_db", "pm_deg", "dm_ms"):
            values = [binding_delay_margin_ms(r) if key == "dm_ms" else r[key] for r in rows if r["channel"] == ch]
            out[f"{ch}.{key}"] = None if any(v is None for v in values) else min(values)
    return out
