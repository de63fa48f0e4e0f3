"""The controllers of autopilot/pd.py and autopilot/fuzzy.py for B cases at once.

Arrays have a leading batch axis and the channel axis last: (B, 3) for (pitch, yaw, roll).
Each lane has its own parameters; the arithmetic is the scalar controllers', operation for
operation, so a lane equals the scalar controller of its case (tests/test_batch_equals_scalar.py).
"""

from __future__ import annotations

import numpy as np

from autopilot.fuzzy import TABLE_I, MembershipLayout
from autopilot.pd import PDGains


class BatchPD:
    """u = kp e + kd de/dt per lane, e = reference - angle (see PDController)."""

    def __init__(self, gains: list[PDGains]) -> None:
        b = len(gains)
        self.kp = np.array([g.kp for g in gains])[:, None]
        self.kd = np.array([g.kd_s for g in gains])[:, None]
        self.tau = np.array([g.derivative_filter_tau_s for g in gains])[:, None]
        self.on_measurement = np.array([g.derivative_on_measurement for g in gains])[:, None]
        self.previous_error = np.zeros((b, 3))
        self.previous_angle = np.zeros((b, 3))
        self.filtered_rate = np.zeros((b, 3))
        self._filtered = bool(np.any(self.tau > 0.0))
        self._measured = bool(np.any(self.on_measurement))

    def __call__(self, reference: np.ndarray, angle: np.ndarray, dt_s: float) -> np.ndarray:
        error = reference - angle
        rate = (error - self.previous_error) / dt_s
        if self._measured:
            rate = np.where(self.on_measurement, -(angle - self.previous_angle) / dt_s, rate)
        if self._filtered:
            alpha = dt_s / (self.tau + dt_s)
            filtered = self.filtered_rate + alpha * (rate - self.filtered_rate)
            self.filtered_rate = np.where(self.tau > 0.0, filtered, self.filtered_rate)
            rate = np.where(self.tau > 0.0, self.filtered_rate, rate)
        self.previous_error = error
        self.previous_angle = angle
        return self.kp * error + self.kd * rate


def _bracket(centers: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per lane and channel: (i, w) as fuzzy._bracket, centers (B, 7) shared by the channels."""
    if (centers == centers[0]).all():  # one layout for every lane (the usual campaign): 1-D look-ups
        c1 = centers[0]
        i = np.minimum(np.searchsorted(c1[1:6], x, side="right"), 5)
        ci, cn = c1[i], c1[i + 1]
        w = (x - ci) / (cn - ci)
        below, above = x <= c1[0], x >= c1[6]
        return np.where(below, 0, np.where(above, 5, i)), np.where(below, 0.0, np.where(above, 1.0, w))
    c = centers[:, None, :]  # (B, 1, 7)
    lo, hi = c[..., 0], c[..., 6]
    # bisect_right(centers, x) - 1 inside the universe: how many of centers[1..6] are <= x
    i = np.sum(x[..., None] >= c[..., 1:6], axis=-1)
    i = np.minimum(i, 5)
    ci = np.take_along_axis(np.broadcast_to(c, (*x.shape, 7)), i[..., None], axis=-1)[..., 0]
    cn = np.take_along_axis(np.broadcast_to(c, (*x.shape, 7)), (i + 1)[..., None], axis=-1)[..., 0]
    w = (x - ci) / (cn - ci)
    below, above = x <= lo, x >= hi
    i = np.where(below, 0, np.where(above, 5, i))
    w = np.where(below, 0.0, np.where(above, 1.0, w))
    return i, w


class BatchFuzzyPD:
    """u = F(angle - reference, d/dt of that) per lane (see FuzzyPDController)."""

    def __init__(self, layouts: list[MembershipLayout], table: tuple[tuple[float, ...], ...] = TABLE_I) -> None:
        b = len(layouts)
        self.error_centers = np.array([lay.error_centers_rad for lay in layouts], dtype=float)
        self.rate_centers = np.array([lay.error_rate_centers_rad_s for lay in layouts], dtype=float)
        self.table = np.array(table, dtype=float)
        self.previous_error = np.zeros((b, 3))

    def __call__(self, reference: np.ndarray, angle: np.ndarray, dt_s: float) -> np.ndarray:
        error = angle - reference
        rate = (error - self.previous_error) / dt_s
        self.previous_error = error
        i, we = _bracket(self.error_centers, error)
        j, wd = _bracket(self.rate_centers, rate)
        e0, e1 = 1.0 - we, we
        d0, d1 = 1.0 - wd, wd
        m00 = np.where(e0 < d0, e0, d0)
        m01 = np.where(e0 < d1, e0, d1)
        m10 = np.where(e1 < d0, e1, d0)
        m11 = np.where(e1 < d1, e1, d1)
        t = self.table
        num = m00 * t[i, j] + m01 * t[i, j + 1] + m10 * t[i + 1, j] + m11 * t[i + 1, j + 1]
        return num / (m00 + m01 + m10 + m11)


def batch_controller(kind: str, gains: list[PDGains], layouts: list[MembershipLayout]) -> BatchPD | BatchFuzzyPD:
    return BatchPD(gains) if kind == "pd" else BatchFuzzyPD(layouts)
