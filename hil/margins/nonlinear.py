"""Beyond small signal: where the fuzzy PD's small-signal loop is unstable, the limit cycle it
grows into, predicted by harmonic balance with a dual-input describing function (the surface,
the stop and the servo's rate limit in cascade) and flown offline beside it."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from autopilot.fuzzy import TABLE_I, fuzzy_surface
from hil.margins.controller_response import (
    channel_filter,
    derivative_response,
)
from hil.margins.linear_plant import (
    plant_response,
    schedule_points,
)
from hil.offline.simulate import simulate
from plant_server.scenario import Scenario
from plant_server.vehicle import ModelDomainError
from rig_support.axes import CHANNELS

DUAL_POINTS = 256  # samples of one period for the biased (dual-input) describing function
NEAR_DC_RAD_S = 1e-7  # the loop's mean, read where the plant's response has its DC value


def dual_input_df(config: AutopilotConfig, bias_rad: float, amplitude_rad: float, w_rad_s: float,
                  period_s: float, limit_rad: float, rate_limit_rad_s: float | None) -> tuple[float, complex]:
    """(mean, first harmonic / A) of the command the plant gets for e = e0 + A sin(wt): the
    surface, the stop (the autopilot clips to full scale) and the servo's rate limit in cascade."""
    lay = config.fuzzy_layout
    theta = np.arange(DUAL_POINTS) * (2 * math.pi / DUAL_POINTS)
    d = complex(derivative_response(np.array([w_rad_s]), period_s)[0])
    e = bias_rad + amplitude_rad * np.sin(theta)
    de = amplitude_rad * abs(d) * np.sin(theta + np.angle(d))
    u = np.clip([fuzzy_surface(lay, TABLE_I, a, b) for a, b in zip(e, de)], -limit_rad, limit_rad)
    if rate_limit_rad_s is not None and np.max(np.abs(np.diff(np.append(u, u[0])))) * DUAL_POINTS * w_rad_s \
            / (2 * math.pi) > rate_limit_rad_s:
        step = rate_limit_rad_s * 2 * math.pi / (w_rad_s * DUAL_POINTS)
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
    # The channel's structural filter is on the sensed angle, ahead of the law: the law's input
    # sees F P, its mean F(0) P(0) (the filters' DC gain is one here, but not by rule).
    near_dc = np.array([NEAR_DC_RAD_S])
    rate_hz = scenario.rate_hz
    p = plant_response(scenario, w, t0)[:, channel, channel] * channel_filter(config, channel, w, rate_hz)
    dc = float((plant_response(scenario, near_dc, t0)[0, channel, channel]
                * channel_filter(config, channel, near_dc, rate_hz)[0]).real)
    ref = scenario.command.as_tuple()[channel]
    limit_rad, rate_limit_rad_s = scenario.swing_limit_rad, scenario.actuator.rate_limit_rad_s
    universe = max(abs(c) for c in config.fuzzy_layout.error_centers_rad)

    def trimmed(a: float, wk: float) -> tuple[float, complex]:
        """Bisect the bias so the mean command holds the mean attitude."""
        lo, hi = -universe, universe
        for _ in range(18):
            mid = 0.5 * (lo + hi)
            mean, _ = dual_input_df(config, mid, a, wk, period, limit_rad, rate_limit_rad_s)
            # F falls with e: above the root the mean command is below what ref + e0 needs
            if mean - (ref + mid) / dc < 0:
                hi = mid
            else:
                lo = mid
        e0 = 0.5 * (lo + hi)
        return e0, dual_input_df(config, e0, a, wk, period, limit_rad, rate_limit_rad_s)[1]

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
    frequency of its spectral peak and half its peak-to-peak; `diverged` (the model's message)
    where the oscillation left the model's domain instead."""
    try:
        tr = simulate(replace(scenario, duration_s=duration_s), config)
    except ModelDomainError as exc:  # asked for exactly where the small signal grows
        return {"diverged": str(exc), "run_s": duration_s}
    x = tr.angle(CHANNELS[channel])[len(tr.t_s) // 2:]
    x = x - x.mean()
    spectrum = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    freqs = np.fft.rfftfreq(len(x), 1.0 / scenario.rate_hz)
    k = int(np.argmax(spectrum[1:])) + 1
    return {"frequency_hz": float(freqs[k]), "amplitude_rad": float((x.max() - x.min()) / 2), "run_s": duration_s}
