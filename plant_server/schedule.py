"""Model coefficients along the flight: a table of flight time against coefficients,
interpolated linearly (held beyond its ends). The run's t = 0 is `start_time_s` on the
table. A table of one row is the frozen model of the paper's t ~ 38 s instant.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

from plant_server.vehicle import VehicleParams

# The coefficients a schedule may carry, in the order the model's rhs takes them.
SCHEDULED = ("pitch_stiffness_per_s2", "pitch_damping_per_s", "pitch_control_per_s2", "roll_damping_per_s",
             "roll_control_per_s2")
POSITIVE = ("pitch_control_per_s2", "roll_control_per_s2")


@dataclass(frozen=True)
class CoefficientSchedule:
    time_s: tuple[float, ...]
    values: dict[str, tuple[float, ...]]  # coefficient -> one value per time
    start_time_s: float

    def coefficients(self, base: VehicleParams, t_s: float) -> tuple[float, float, float, float, float]:
        """(a0, a1, b, r1, rb) at run time t: scheduled ones interpolated, others from base."""
        tf = self.start_time_s + t_s
        times = self.time_s
        i = bisect.bisect_right(times, tf)
        out = []
        for name in SCHEDULED:
            column = self.values.get(name)
            if column is None:
                out.append(getattr(base, name))
            elif i == 0:
                out.append(column[0])
            elif i == len(times):
                out.append(column[-1])
            else:
                t0, t1 = times[i - 1], times[i]
                w = (tf - t0) / (t1 - t0)
                out.append(column[i - 1] + w * (column[i] - column[i - 1]))
        return (out[0], out[1], out[2], out[3], out[4])
