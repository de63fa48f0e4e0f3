"""The controllers' frequency responses, as implemented: the PD's backward-difference derivative
and its backward-Euler filter; the fuzzy PD by its describing function (its small-signal limit
as the amplitude goes to zero, or at a given amplitude) or by its axis slopes; and each channel's
structural filter after it."""

from __future__ import annotations

import functools
import math

import numpy as np

from autopilot.attitude import AutopilotConfig
from autopilot.filters import response as filter_response
from autopilot.fuzzy import TABLE_I, fuzzy_surface, surface_values

SMALL_AMPLITUDE = 1e-6  # of the universe: the describing function's small-signal limit
DF_POINTS = 2048  # samples of one period for the describing function's first harmonic
COARSE_DF_FREQUENCIES = 160  # where the describing function is computed; interpolated between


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
    """The describing function on COARSE_DF_FREQUENCIES, interpolated between (it is smooth in w);
    cached, since a campaign asks for the same layout case after case."""
    coarse = np.logspace(math.log10(w_lo), math.log10(w_hi), COARSE_DF_FREQUENCIES)
    return coarse, describing_function(config, amplitude_rad, coarse, period_s)


def filtered_controllers(config: AutopilotConfig, c: np.ndarray, w_rad_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """(nw, 3): each channel's controller after its structural filter (or c itself, (nw,),
    without filters)."""
    if not config.filters.active:
        return c
    sos = config.filters.design(rate_hz)
    return np.stack([c * filter_response(sos[i], w_rad_s, rate_hz) for i in range(3)], axis=1)



def loop_controllers(config: AutopilotConfig, w_rad_s: np.ndarray, rate_hz: float, fuzzy_model: str = "describing",
                     amplitude_rad: float | None = None) -> np.ndarray:
    """The controllers as the loop sees them: the law's response after each channel's structural
    filter (as filtered_controllers)."""
    c = controller_response(config, w_rad_s, 1.0 / rate_hz, fuzzy_model, amplitude_rad=amplitude_rad)
    return filtered_controllers(config, c, w_rad_s, rate_hz)


def channel_filter(config: AutopilotConfig, channel: int, w_rad_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """One channel's structural filter F(e^{iwT}) on the sensed angle (ones without filters)."""
    if not config.filters.active:
        return np.ones(len(w_rad_s), dtype=complex)
    return filter_response(config.filters.design(rate_hz)[channel], w_rad_s, rate_hz)
