"""Swing-angle (fin / gimbal) saturation at a configurable limit, counted per channel."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from plant_server.vehicle import Command

CHANNELS = ("pitch", "yaw", "roll")


@dataclass
class SwingLimiter:
    """Clips each commanded swing angle to +/- limit_rad and counts every clip.

    A clip is counted per channel per control update, so the counts say how many
    periods each actuator spent against its stop. A non-finite command (NaN, inf) is
    never applied: that channel holds its previous output, and the hold is counted.
    """

    limit_rad: float
    saturation_counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))
    non_finite_counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CHANNELS, 0))
    last: Command = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not self.limit_rad > 0.0:
            raise ValueError(f"swing limit must be positive, got {self.limit_rad!r}")

    def __call__(self, command: Command) -> Command:
        lim = self.limit_rad
        out = []
        for name, value, previous in zip(CHANNELS, command, self.last):
            if not math.isfinite(value):
                value = previous
                self.non_finite_counts[name] += 1
            elif value > lim:
                value = lim
                self.saturation_counts[name] += 1
            elif value < -lim:
                value = -lim
                self.saturation_counts[name] += 1
            out.append(value)
        self.last = (out[0], out[1], out[2])
        return self.last
