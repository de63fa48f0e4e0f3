"""A swing command's guard and clip, written once for the plant, the autopilot and the batch lanes.

A command is clipped to +/- limit; a non-finite one (NaN, inf) is never clipped, because min and
max would turn a NaN into a full deflection of either sign depending on their order. What a
non-finite command becomes is the caller's policy: the plant holds the channel's last output
(`guarded`), the autopilot node answers nothing at all.
"""

from __future__ import annotations

import math

from rig_support.jit import kernel

# What `guarded` did to a command.
KEPT, CLIPPED, HELD = 0, 1, 2


@kernel
def clip(value: float, limit: float) -> float:
    """A finite command within +/- limit."""
    return min(limit, max(-limit, value))


@kernel
def guarded(value: float, last: float, limit: float) -> tuple[float, int]:
    """(the output, KEPT / CLIPPED / HELD): a non-finite command holds `last`."""
    if not math.isfinite(value):
        return last, HELD
    out = clip(value, limit)
    return out, (KEPT if out == value else CLIPPED)


def clip3(command: tuple[float, float, float], limit: float) -> tuple[float, float, float]:
    """Each finite channel clipped; a non-finite one passed on as it is, for the caller's guard."""
    a, b, c = command
    return (clip(a, limit) if math.isfinite(a) else a, clip(b, limit) if math.isfinite(b) else b,
            clip(c, limit) if math.isfinite(c) else c)
