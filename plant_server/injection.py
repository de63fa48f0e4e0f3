"""What the plant adds to the commands it applies, beside the loop: `hil margins --measure`'s
loop-break multisine on the pitch command (hil/margins/measure.py reads it back from the
recording's injection records and the commands around it)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_server.command_timing import Actuation
from plant_server.vehicle import Command

Sines = tuple[tuple[float, float, float], ...]  # (w rad/s, amplitude rad, phase rad) each


@dataclass
class Multisine:
    """Adds d(t) = sum a sin(w t + p) to every pitch command acting in a period (lockstep: the
    one answering it), and to the command in effect when none arrives."""

    sines: Sines
    period_s: float
    _uninjected: Command = (0.0, 0.0, 0.0)  # the command in effect, before the multisine

    def __call__(self, k: int, actuations: list[Actuation[Command]],
                 acting_seq: int | None) -> tuple[list[Actuation[Command]], float]:
        """(period k's actuations with the multisine added, the value added)."""
        t = k * self.period_s
        d = sum(a * math.sin(w * t + p) for w, a, p in self.sines)
        if not actuations:  # the command in effect goes on, with this period's injection
            actuations = [Actuation(0.0, self._uninjected, acting_seq)]
        self._uninjected = actuations[-1].command
        return [Actuation(a.offset_s, (a.command[0] + d, a.command[1], a.command[2]), a.state_seq)
                for a in actuations], d
