"""Whether the structure's oscillation grows, judged from what a run recorded.

The bending the sensor station reads is the sent (measured) angle less the true one: each mode's
slope times its displacement, plus the sensors' own errors. Its first difference keeps the
modes (tens to hundreds of rad/s) and drops what drifts slowly (an integrated attitude's bias):
the growth rate is a line through the logarithm of that difference's RMS in windows of
WINDOW_S, from SKIP_S after T-0 (the step's own transient) to the end. An unstable mode grows
at its closed-loop pole's rate until the servo's rate limit holds it; a stable one decays to the
sensors' noise floor, where the line flattens: GROWS_PER_S splits the two.
"""

from __future__ import annotations

import math

import numpy as np

WINDOW_S = 0.25
SKIP_S = 0.5
GROWS_PER_S = 0.3  # e-folding within about 3 s; a stable mode's line is at or below 0


def windows(n_samples: int, rate_hz: float) -> tuple[int, int, int]:
    """(first difference index of the first window, window width, number of windows) for a run of
    n_samples samples: the layout the batch lanes accumulate in (hil/offline/lanes.py)."""
    start, width = round(SKIP_S * rate_hz), max(1, round(WINDOW_S * rate_hz))
    return start, width, max(0, (n_samples - 1 - start) // width)


def fitted_rate_per_s(sums_sq: np.ndarray, rate_hz: float) -> float | None:
    """The growth rate from each window's sum of squared first differences (windows() layout)."""
    start, width, _ = windows(0, rate_hz)
    count = len(sums_sq)
    if count < 3:
        return None
    rms = np.sqrt(np.asarray(sums_sq, dtype=float) / width)
    if not np.all(np.isfinite(rms)):
        return math.inf
    if np.any(rms <= 0.0):
        return None
    t = (start + (np.arange(count) + 0.5) * width) / rate_hz
    return float(np.polyfit(t, np.log(rms), 1)[0])


def growth_rate_per_s(sensed_rad: np.ndarray, true_rad: np.ndarray, rate_hz: float) -> float | None:
    """The growth rate (1/s) of the bending as sensed; None when the run is too short to fit
    (fewer than three windows after SKIP_S)."""
    d = np.diff(np.asarray(sensed_rad, dtype=float) - np.asarray(true_rad, dtype=float))
    start, width, count = windows(len(d) + 1, rate_hz)
    if count < 3:
        return None
    chunks = d[start:start + count * width].reshape(count, width)
    return fitted_rate_per_s(np.sum(chunks * chunks, axis=1), rate_hz)


def describe(channel: str, rate_per_s: float | None) -> str:
    if rate_per_s is None:
        return f"{channel}: too short to judge"
    verdict = "GROWS" if rate_per_s > GROWS_PER_S else "does not grow"
    return f"{channel} bending as sensed {verdict} ({rate_per_s:+.2f} 1/s)"
