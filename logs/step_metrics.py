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

from rig_support.jit import compiled, kernel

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


@kernel
def step_metric_numbers(t: np.ndarray, y: np.ndarray, command: float) -> tuple[float, ...]:
    """The metrics of METRIC_NAMES in order, NaN where one is undefined (all of them for a
    zero or non-finite command or a non-finite response). A kernel: the batch engine's lane
    loop computes each lane's metrics compiled; `step_metrics` is its Python face."""
    nan = math.nan
    n = y.shape[0]
    undefined = (nan, nan, nan, nan, nan, nan)
    if command == 0.0 or not math.isfinite(command):
        return undefined
    for k in range(n):
        if not math.isfinite(y[k]):
            return undefined
    # Work in the direction of the command so negative steps read like positive ones.
    sign = 1.0 if command > 0 else -1.0
    r = abs(command)
    y_final = sign * y[n - 1]
    peak_index = 0
    for k in range(1, n):
        if sign * y[k] > sign * y[peak_index]:  # the first largest, as argmax
            peak_index = k
    excess = max(0.0, sign * y[peak_index] - y_final)
    rel_final = excess / abs(y_final) if y_final != 0.0 else nan
    rise = settling = nan
    if y_final > 0.0:
        low, high = _first_at_or_beyond(y, sign, RISE_LOW * y_final), _first_at_or_beyond(y, sign, RISE_HIGH * y_final)
        if low >= 0 and high >= 0:
            rise = t[high] - t[low]
        settled = 0  # the first sample after the last one outside the band
        for k in range(n - 1, -1, -1):
            if abs(sign * y[k] / y_final - 1.0) >= SETTLING_BAND:
                settled = k + 1
                break
        if settled < n:
            settling = t[settled]
    return (abs(r - y_final) / r, excess / r, rel_final, rise, settling, t[peak_index])


@kernel
def _first_at_or_beyond(y: np.ndarray, sign: float, level: float) -> int:
    for k in range(y.shape[0]):
        if sign * y[k] >= level:
            return k
    return -1


_step_metric_numbers = compiled(step_metric_numbers)


def step_metrics(t: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray, command: float) -> StepMetrics:
    """Metrics of response y(t) to a step of size `command` applied at t[0]."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1 or t.size < 2:
        raise ValueError("step_metrics needs matching t and y with at least two samples")
    values = _step_metric_numbers(t, y, float(command))
    return dict(zip(METRIC_NAMES, (None if math.isnan(v) else float(v) for v in values)))  # type: ignore[return-value]
