"""Model coefficients along the flight: a table of flight time against coefficients,
interpolated linearly (held beyond its ends). The run's t = 0 is `start_time_s` on the
table. A table of one row is the frozen model of the paper's t ~ 38 s instant.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

from plant_server.vehicle import MOMENT_PARAMETERS, VehicleParams, moment_coefficients
from rig_support.jit import kernel

# The coefficients a schedule may carry, in the order the model's rhs takes them.
SCHEDULED = MOMENT_PARAMETERS
POSITIVE = ("pitch_control_per_s2", "roll_control_per_s2")


@dataclass(frozen=True)
class CoefficientSchedule:
    time_s: tuple[float, ...]
    values: dict[str, tuple[float, ...]]  # coefficient -> one value per time
    start_time_s: float
    # A structural mode's parameters along the flight (plant_server/flex.py), keyed
    # (kind, channel, index, key) as "bending.pitch.frequency_rad_s[0]" names them in the file.
    mode_values: dict[tuple[str, str, int, str], tuple[float, ...]] = field(default_factory=dict)

    @cached_property
    def table(self) -> ScheduleTable:
        """The schedule as the kernels take it."""
        mask = np.array([name in self.values for name in SCHEDULED])
        columns = [self.values.get(name, (0.0,) * len(self.time_s)) for name in SCHEDULED]
        return ScheduleTable(np.array(self.time_s, dtype=float), np.array(columns, dtype=float).T.copy(), mask)

    def coefficients(self, base: VehicleParams, t_s: float) -> tuple[float, float, float, float, float]:
        """(a0, a1, b, r1, rb) at run time t: scheduled ones interpolated, others from base."""
        c = scheduled_coefficients(self.start_time_s + t_s, (*moment_coefficients(base), 0.0, 0.0, 0.0, 0.0),
                                   *self.table)
        return (c[0], c[1], c[2], c[3], c[4])


class ScheduleTable(NamedTuple):
    time_s: np.ndarray  # (m,)
    values: np.ndarray  # (m, 5): the SCHEDULED columns (0 where not scheduled)
    scheduled: np.ndarray  # (5,) bool


NO_SCHEDULE = ScheduleTable(np.empty(0), np.empty((0, 5)), np.zeros(5, dtype=bool))


@kernel
def interpolated(times: np.ndarray, column: np.ndarray, i: int, tf: float) -> float:
    if i == 0:
        return float(column[0])
    if i == len(times):
        return float(column[len(times) - 1])
    t0, t1 = times[i - 1], times[i]
    w = (tf - t0) / (t1 - t0)
    return float(column[i - 1] + w * (column[i] - column[i - 1]))


@kernel
def scheduled_coefficients(tf: float, c: tuple[float, ...], times: np.ndarray, values: np.ndarray,
                           scheduled: np.ndarray) -> tuple[float, ...]:
    """The coefficient tuple c (vehicle COEFFICIENTS) at flight time tf: the scheduled ones
    interpolated in the table (held beyond its ends), the others as given."""
    n = len(times)
    if n == 0:
        return c
    i = 0  # bisect_right: how many times are <= tf
    while i < n and times[i] <= tf:
        i += 1
    a0 = interpolated(times, values[:, 0], i, tf) if scheduled[0] else c[0]
    a1 = interpolated(times, values[:, 1], i, tf) if scheduled[1] else c[1]
    b = interpolated(times, values[:, 2], i, tf) if scheduled[2] else c[2]
    r1 = interpolated(times, values[:, 3], i, tf) if scheduled[3] else c[3]
    rb = interpolated(times, values[:, 4], i, tf) if scheduled[4] else c[4]
    return (a0, a1, b, r1, rb, c[5], c[6], c[7], c[8])
