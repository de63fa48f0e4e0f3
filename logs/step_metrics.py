"""Step-response metrics, shared by `hil simulate` and `hil review`.

Definitions (a step of size r from rest, final value y_f = last sample):
  sse                 |r - y_f| / |r|                (paper: fraction of the command)
  overshoot           max(0, peak - y_f) / |r|       (paper: fraction of the command)
  overshoot_rel_final max(0, peak - y_f) / |y_f|     (the textbook / python-control one)
  rise_time_s         first time y reaches 90 % of y_f minus first time it reaches 10 %
  settling_time_s     first sample after the last one outside +/- 2 % of y_f
  peak_time_s         time of the largest excursion in the direction of y_f
"peak" is measured in the direction of the command. With a zero command the
fractions are undefined and every metric is None (JSON null). Rise, settling
and peak times follow python-control's `step_info`, so the two can be compared.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypedDict

import numpy as np

RISE_LOW, RISE_HIGH = 0.1, 0.9
SETTLING_BAND = 0.02


class StepMetrics(TypedDict):
    sse: float | None
    overshoot: float | None
    overshoot_rel_final: float | None
    rise_time_s: float | None
    settling_time_s: float | None
    peak_time_s: float | None


METRIC_NAMES = tuple(StepMetrics.__annotations__)
UNDEFINED: StepMetrics = dict.fromkeys(METRIC_NAMES, None)  # type: ignore[assignment]


def _first_at_or_beyond(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    idx = np.nonzero(y >= level)[0]
    return float(t[idx[0]]) if idx.size else None


def step_metrics(t: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray, command: float) -> StepMetrics:
    """Metrics of response y(t) to a step of size `command` applied at t[0]."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.size < 2:
        raise ValueError("step_metrics needs matching t and y with at least two samples")
    if command == 0.0 or not math.isfinite(command) or not np.all(np.isfinite(y)):
        return dict(UNDEFINED)  # type: ignore[return-value]
    # Work in the direction of the command so negative steps read like positive ones.
    sign = 1.0 if command > 0 else -1.0
    ys = sign * y
    r = abs(command)
    y_final = float(ys[-1])
    peak_index = int(np.argmax(ys))
    excess = max(0.0, float(ys[peak_index]) - y_final)
    out: StepMetrics = {
        "sse": abs(r - y_final) / r,
        "overshoot": excess / r,
        "overshoot_rel_final": excess / abs(y_final) if y_final != 0.0 else None,
        "rise_time_s": None,
        "settling_time_s": None,
        "peak_time_s": float(t[peak_index]),
    }
    if y_final > 0.0:
        t_low = _first_at_or_beyond(t, ys, RISE_LOW * y_final)
        t_high = _first_at_or_beyond(t, ys, RISE_HIGH * y_final)
        if t_low is not None and t_high is not None:
            out["rise_time_s"] = t_high - t_low
        outside = np.nonzero(np.abs(ys / y_final - 1.0) >= SETTLING_BAND)[0]
        settled = 0 if outside.size == 0 else int(outside[-1]) + 1
        if settled < t.size:
            out["settling_time_s"] = float(t[settled])
    return out
