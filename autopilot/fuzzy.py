"""Fuzzy PD controller of paper section IV.B.

Two inputs, e and de/dt, seven triangular sets each (NB NM NS ZE PS PM PB),
rule AND = min, crisp output by centre average over the rule centres of TABLE I.

Facts found when reproducing the paper (see docs/paper-reproduction.md):
  * TABLE I as printed stabilises only when fed e = angle - reference;
  * inputs beyond the outermost sets must saturate, or no rule fires;
  * the membership layout sets the steady-state error.

The rule surface and the law are kernels (rig_support/jit.py): interpreted in the autopilot,
compiled in the batch engine, the same numbers either way.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, NamedTuple

from rig_support.jit import compiled, kernel

SET_NAMES = ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")

# TABLE I of the paper: rows = e set, columns = de/dt set, both NB..PB.
TABLE_I: tuple[tuple[float, ...], ...] = (
    (21, 21, 21, 21, 14, 7, 0),
    (21, 21, 21, 14, 7, 0, -7),
    (21, 21, 14, 7, 0, -7, -14),
    (21, 14, 7, 0, -7, -14, -21),
    (14, 7, 0, -7, -14, -21, -21),
    (7, 0, -7, -14, -21, -21, -21),
    (0, -7, -14, -21, -21, -21, -21),
)

# Default layout: sets halve in width toward zero (0, 1/4, 1/2, 1 of the universe),
# fine resolution near equilibrium. With the paper's plant this gives a steady-state
# error of 0.0149 for a 1 rad step (paper: 0.015); a uniform layout gives 0.0197.
DEFAULT_ERROR_CENTERS_RAD = (-0.5, -0.25, -0.125, 0.0, 0.125, 0.25, 0.5)
DEFAULT_ERROR_RATE_CENTERS_RAD_S = (-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0)


def _check_centers(name: str, centers: tuple[float, ...]) -> None:
    if len(centers) != len(SET_NAMES):
        raise ValueError(f"{name}: need {len(SET_NAMES)} set centres, got {len(centers)}")
    if any(b <= a for a, b in itertools.pairwise(centers)):
        raise ValueError(f"{name}: set centres must be strictly increasing, got {centers}")


@dataclass(frozen=True)
class MembershipLayout:
    """Centres of the seven triangular sets of each input.

    Each triangle peaks at its centre and has its feet on the neighbouring centres
    (a Ruspini partition: memberships sum to one). Inputs are clamped to the
    outermost centres, so the outer sets saturate as shoulders.
    """

    error_centers_rad: tuple[float, ...] = DEFAULT_ERROR_CENTERS_RAD
    error_rate_centers_rad_s: tuple[float, ...] = DEFAULT_ERROR_RATE_CENTERS_RAD_S

    def __post_init__(self) -> None:
        _check_centers("error_centers_rad", tuple(self.error_centers_rad))
        _check_centers("error_rate_centers_rad_s", tuple(self.error_rate_centers_rad_s))

    @classmethod
    def uniform(cls, error_half_width_rad: float = 0.5, error_rate_half_width_rad_s: float = 20.0) -> MembershipLayout:
        def spread(w: float) -> tuple[float, ...]:
            return tuple(w * k / 3.0 for k in range(-3, 4))

        return cls(spread(error_half_width_rad), spread(error_rate_half_width_rad_s))


@kernel
def bracket(centers: tuple[float, ...], x: float) -> tuple[int, float]:
    """(i, w): x lies between centers[i] and centers[i+1] with membership 1-w in set i
    and w in set i+1; x is clamped to the universe first (outer sets saturate)."""
    if x <= centers[0]:
        return 0, 0.0
    if x >= centers[6]:
        return 5, 1.0
    # bisect_right(centers, x) - 1 inside the universe: how many inner centres are <= x
    # (seven sets, MembershipLayout checks it; counted, not searched: a third of the
    # interpreted autopilot's time went to a loop here).
    i = int(x >= centers[1]) + int(x >= centers[2]) + int(x >= centers[3]) + int(x >= centers[4]) + int(
        x >= centers[5])
    return i, (x - centers[i]) / (centers[i + 1] - centers[i])


def memberships(centers: tuple[float, ...], x: float) -> list[tuple[int, float]]:
    """Non-zero (set index, membership) pairs of x, with x clamped to the universe."""
    i, w = bracket(centers, x)
    return [(k, mu) for k, mu in ((i, 1.0 - w), (i + 1, w)) if mu > 0.0]


@kernel
def rule_surface(error_centers: tuple[float, ...], rate_centers: tuple[float, ...],
                 table: tuple[tuple[float, ...], ...], e: float, de: float) -> float:
    """F(e, de): the table's function (rows = e, columns = de).

    At most two sets of each input fire, so at most four rules; AND = min and the
    centre average over them, unrolled because this runs per channel per period.
    """
    i, we = bracket(error_centers, e)
    j, wd = bracket(rate_centers, de)
    e0, e1 = 1.0 - we, we
    d0, d1 = 1.0 - wd, wd
    m00 = e0 if e0 < d0 else d0
    m01 = e0 if e0 < d1 else d1
    m10 = e1 if e1 < d0 else d0
    m11 = e1 if e1 < d1 else d1
    row0, row1 = table[i], table[i + 1]
    num = m00 * row0[j] + m01 * row0[j + 1] + m10 * row1[j] + m11 * row1[j + 1]
    return num / (m00 + m01 + m10 + m11)


class FuzzyState(NamedTuple):
    """One channel's fuzzy PD between samples."""

    previous_error_rad: float = 0.0


def fuzzy_primed(reference_rad: float, angle_rad: float) -> FuzzyState:
    """The state that starts the fuzzy PD at this operating point without a derivative kick."""
    return FuzzyState(angle_rad - reference_rad)


@kernel
def fuzzy_law(error_centers: tuple[float, ...], rate_centers: tuple[float, ...],
              table: tuple[tuple[float, ...], ...], state: FuzzyState, reference_rad: float,
              angle_rad: float, dt_s: float) -> tuple[float, FuzzyState]:
    """(u, the next sample's state): u = F(angle - reference, d/dt of that)."""
    error = angle_rad - reference_rad
    rate = (error - state.previous_error_rad) / dt_s
    return rule_surface(error_centers, rate_centers, table, error, rate), FuzzyState(error)


@compiled
def surface_values(error_centers: tuple[float, ...], rate_centers: tuple[float, ...],
                   table: tuple[tuple[float, ...], ...], e: Any, de: Any, out: Any) -> None:
    """out[i] = F(e[i], de[i]) for arrays of points: the surface over a grid in one call (the
    describing function asks for 300,000 points; interpreted, one call each took 20 s)."""
    for i in range(e.shape[0]):
        out[i] = rule_surface(error_centers, rate_centers, table, e[i], de[i])


def fuzzy_surface(layout: MembershipLayout, table: tuple[tuple[float, ...], ...], e: float, de: float) -> float:
    """F(e, de): TABLE I's function as printed (rows = e, columns = de)."""
    return rule_surface(layout.error_centers_rad, layout.error_rate_centers_rad_s, table, e, de)


class FuzzyPDController:
    """Fuzzy PD for one channel: u = F(angle - reference, d/dt of that).

    The sign convention is fact (a) above: TABLE I expects e = angle - reference.
    The state starts at 0 for the same reason as the classical PD's.
    """

    def __init__(self, layout: MembershipLayout = MembershipLayout(),
                 table: tuple[tuple[float, ...], ...] = TABLE_I, state: FuzzyState = FuzzyState()) -> None:
        self.layout = layout
        self.table = table
        self.state = state

    def retune(self, layout: MembershipLayout) -> None:
        """This layout from the next sample on; the state carries on (a ground station's PARAM_SET)."""
        self.layout = layout

    def prime(self, reference_rad: float, angle_rad: float) -> None:
        """Start from this operating point without a derivative kick (bumpless start)."""
        self.state = fuzzy_primed(reference_rad, angle_rad)

    def __call__(self, reference_rad: float, angle_rad: float, dt_s: float) -> float:
        u, self.state = fuzzy_law(self.layout.error_centers_rad, self.layout.error_rate_centers_rad_s, self.table,
                                  self.state, reference_rad, angle_rad, dt_s)
        return u
