"""Each channel's loop broken at its swing command with the other two closed (launch-vehicle
practice), its gain, phase, delay and disk margins (python-control's `stability_margins` on the
loop's frequency response), and the poles of the three loops closed, assembled in state space."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from hil.margins.controller_response import (
    fuzzy_axis_slopes,
)
from hil.margins.extra import python_control, scipy_module
from hil.margins.linear_plant import (
    continuous_plant,
    discrete_plant,
    plant_delay_periods,
    schedule_points,
)
from plant_server.flex import SLOSH, rows_at
from plant_server.scenario import Scenario

N_FREQUENCIES = 4000


def frequency_grid(period_s: float, n: int = N_FREQUENCIES) -> np.ndarray:
    return np.logspace(-2, math.log10(0.999 * math.pi / period_s), n)


MODE_POINTS = 201  # per structural mode, across its resonance's band
MODE_BAND_HALF_WIDTHS = 20.0  # the band: +/- this many zeta w (ten half-power bandwidths, 2 zeta w each) either side
MIN_MODE_DAMPING = 1e-4  # an undamped mode still gets a band


def structure_grid(scenario: Scenario, w_rad_s: np.ndarray) -> np.ndarray:
    """The grid with each lightly damped mode's resonance sampled densely (a log grid puts
    two or three points across a 0.5 %-damped peak and misses its height)."""
    dense = [w_rad_s]
    points = [t for _, t in schedule_points(scenario)] if scenario.schedule and scenario.schedule.mode_values else [0.0]
    rows = np.vstack([rows_at(scenario.structure, scenario.schedule, t) for t in points])
    for _, kind, wm, zeta, gain, _ in rows:
        # A slosh mass's resonance with the body sits near w sqrt(1 + mu): the band spans both.
        top = wm * math.sqrt(1.0 + gain) if kind == SLOSH else wm
        half = MODE_BAND_HALF_WIDTHS * max(zeta, MIN_MODE_DAMPING)  # of the frequency, either side
        lo, hi = max(wm - half * wm, w_rad_s[0]), min(top + half * top, w_rad_s[-1])
        if hi > lo:  # a mode above the grid (at or past Nyquist) has no band to sample
            dense.append(np.linspace(lo, hi, MODE_POINTS))
    return np.unique(np.concatenate(dense)) if len(dense) > 1 else w_rad_s


def analysis_grid(scenario: Scenario, n: int = N_FREQUENCIES) -> np.ndarray:
    """The frequencies the margins are read on: the rate's log grid, dense across each mode."""
    return structure_grid(scenario, frequency_grid(1.0 / scenario.rate_hz, n))


def broken_loop(p: np.ndarray, c: np.ndarray, channel: int) -> np.ndarray:
    """L_i(w): channel i broken at its command, the other two closed (u_j = -C_j y_j). c is one
    controller for every channel (nw,) or one per channel (nw, 3)."""
    per_channel = c if c.ndim == 2 else np.repeat(c[:, None], 3, axis=1)
    others = np.ones(3)
    others[channel] = 0.0
    kd = per_channel * others  # (nw, 3): the diagonal of the other loops' controllers
    closed = np.linalg.solve(np.eye(3) + p * kd[:, None, :], p)
    return per_channel[:, channel] * closed[:, channel, channel]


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
    control = python_control()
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
    tf2ss = scipy_module("signal").tf2ss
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
