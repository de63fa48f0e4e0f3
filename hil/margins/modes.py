"""Margins per structural mode: is each bending or slosh mode gain-stabilised or phase-stabilised,
and by how much.

A mode is judged on the broken loop in its band (its frequency / MODE_BAND to times it):

  gain-stabilised    the loop's gain stays below 0 dB across the band: the margin is how far
                     below (the attenuation at the mode's peak), and no delay moves it;
  phase-stabilised   the loop crosses 0 dB in the band: the margin is the phase margin at the
                     crossing(s) there, and the extra delay it bears is that phase over the
                     crossing's frequency, which is where the rig's latency costs margin;
  UNSTABLE           a closed-loop pole outside the unit circle at a frequency in the band.

The rigid margins beside them come from the same loop with the structure taken out (the
structural filters stay in), so they are the margins the filter leaves the rigid body.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from plant_server.flex import BENDING, COL_CHANNEL, COL_FREQUENCY, COL_KIND, MODE_CHANNELS, NO_STRUCTURE, rows_at
from plant_server.scenario import Scenario

MODE_BAND = 1.5  # a mode's band: [w / 1.5, 1.5 w]; modes closer than this share their crossings
ABOVE_NYQUIST = "above Nyquist (not judged)"  # a mode whose band lies wholly past the loop's Nyquist frequency


def rigid(scenario: Scenario) -> Scenario:
    """The scenario with its bending and slosh taken out (and their schedule entries)."""
    schedule = None if scenario.schedule is None else replace(scenario.schedule, mode_values={})
    return replace(scenario, structure=NO_STRUCTURE, schedule=schedule)


def rigid_body(scenario: Scenario) -> Scenario:
    """The scenario the rigid margins are read on: without its modes, where it has any."""
    return rigid(scenario) if structure_modes(scenario) else scenario


def structure_modes(scenario: Scenario, time_s: float = 0.0) -> list[dict[str, Any]]:
    """Each mode: its channel, kind and frequency at run time `time_s` (a schedule may move it)."""
    out = []
    for row in rows_at(scenario.structure, scenario.schedule, time_s):
        channel, kind, w = int(row[COL_CHANNEL]), int(row[COL_KIND]), float(row[COL_FREQUENCY])
        out.append({"channel": MODE_CHANNELS[channel], "kind": "bending" if kind == BENDING else "slosh",
                    "frequency_rad_s": w})
    return out


def _unstable_near(poles: np.ndarray, frequency_rad_s: float, period_s: float) -> int:
    frequency = np.abs(np.angle(poles)) / period_s
    near = (frequency >= frequency_rad_s / MODE_BAND) & (frequency <= frequency_rad_s * MODE_BAND)
    return int(np.count_nonzero(np.abs(poles[near]) >= 1.0))


def mode_margins(loop: np.ndarray, w_rad_s: np.ndarray, frequency_rad_s: float, poles: np.ndarray | None,
                 period_s: float, rigid_poles: np.ndarray | None = None) -> dict[str, Any]:
    """One mode's verdict on the broken loop (see the module's doc). With the closed loop's poles,
    the mode is UNSTABLE when more poles lie outside the unit circle in its band than the rigid
    loop's own (`rigid_poles`: an unstable rigid loop crossing over in the band is not the mode's)."""
    band = (w_rad_s >= frequency_rad_s / MODE_BAND) & (w_rad_s <= frequency_rad_s * MODE_BAND)
    if not band.any():
        # Past Nyquist by more than the band: the sampled loop folds it down among the others, and
        # no band of this grid is its own. Said, not judged (the closed loop's radius still is).
        return {"peak_db": None, "peak_w_rad_s": None, "attenuation_db": None, "pm_deg": None,
                "crossing_w_rad_s": None, "dm_ms": None, "status": ABOVE_NYQUIST}
    wb, lb = w_rad_s[band], loop[band]
    gain = np.abs(lb)
    i = int(np.argmax(gain))
    out: dict[str, Any] = {"peak_db": float(20 * math.log10(gain[i])), "peak_w_rad_s": float(wb[i]),
                           "attenuation_db": None, "pm_deg": None, "crossing_w_rad_s": None, "dm_ms": None}
    unstable = False
    if poles is not None:
        own = 0 if rigid_poles is None else _unstable_near(rigid_poles, frequency_rad_s, period_s)
        unstable = _unstable_near(poles, frequency_rad_s, period_s) > own
    if gain[i] < 1.0:
        out["attenuation_db"] = -out["peak_db"]
        out["status"] = "UNSTABLE" if unstable else "gain-stabilised"
        return out
    # Each 0 dB crossing in the band, interpolated between grid points.
    crossings = np.nonzero(np.diff(np.sign(gain - 1.0)))[0]
    pms, dms, ws = [], [], []
    for j in crossings:
        g0, g1 = math.log(gain[j]), math.log(gain[j + 1])
        f = -g0 / (g1 - g0)
        wc = float(wb[j] + f * (wb[j + 1] - wb[j]))
        phase = float(np.angle(lb[j]) + f * np.angle(lb[j + 1] / lb[j]))
        pm = math.degrees(math.remainder(phase + math.pi, 2 * math.pi))
        pms.append(pm)
        ws.append(wc)
        # A delay turns the crossing clockwise: it reaches -1 after its phase margin mod 360.
        dms.append(math.radians(pm % 360.0) / wc)
    k = int(np.argmin(np.abs(pms))) if pms else None
    if k is not None:
        out["pm_deg"], out["crossing_w_rad_s"] = pms[k], ws[k]
        out["dm_ms"] = None if unstable else 1e3 * min(dms)
    if poles is None:  # a heuristic where the poles were not asked for: a crossing on the wrong side
        unstable = bool(pms) and min(pms) <= 0.0
    if unstable:
        out["dm_ms"] = None
    out["status"] = "UNSTABLE" if unstable else "phase-stabilised"
    return out


def binding(row: dict[str, Any]) -> tuple[float | None, str]:
    """(the smallest delay margin of a row, which margin it is): the rigid loop's or a
    phase-stabilised mode's; (None, ...) with an unstable mode or no margin at all."""
    if any(mode["status"] == "UNSTABLE" for mode in row.get("modes", [])):
        return None, "a mode is UNSTABLE"
    best, what = row["dm_ms"], "rigid"
    for mode in row.get("modes", []):
        dm = mode["dm_ms"]
        if mode["status"] == "phase-stabilised" and dm is not None and (best is None or dm < best):
            best, what = dm, f"{mode['kind']} {mode['frequency_rad_s']:g} rad/s"
    return best, what


def binding_delay_margin_ms(row: dict[str, Any]) -> float | None:
    return binding(row)[0]
