"""Classical PD controller of paper section IV.A: u = kp e + kd de/dt.

`pd_law` is the control law, written once as a kernel (rig_support/jit.py), over a channel's
`PDState`: the autopilot runs it interpreted (numba is not needed to fly), the batch engine
compiled, so both keep a channel's state in the one shape the law takes and returns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from rig_support.jit import kernel

PAPER_KP = 5.84
PAPER_KD_S = 0.351


@dataclass(frozen=True)
class PDGains:
    kp: float = PAPER_KP
    kd_s: float = PAPER_KD_S
    # Options a real autopilot would use; both off in the paper preset.
    derivative_filter_tau_s: float = 0.0
    derivative_on_measurement: bool = False


    @property
    def numbers(self) -> tuple[float, float, float, bool]:
        return (self.kp, self.kd_s, self.derivative_filter_tau_s, self.derivative_on_measurement)


class PDState(NamedTuple):
    """One channel's PD between samples: what the next sample's law needs of the last."""

    previous_error_rad: float = 0.0
    previous_angle_rad: float = 0.0
    filtered_rate_rad_s: float = 0.0


def pd_primed(reference_rad: float, angle_rad: float) -> PDState:
    """The state that starts the PD at this operating point without a derivative kick."""
    return PDState(reference_rad - angle_rad, angle_rad, 0.0)


@kernel
def pd_law(kp: float, kd_s: float, tau_s: float, on_measurement: bool, state: PDState, reference_rad: float,
           angle_rad: float, dt_s: float) -> tuple[float, PDState]:
    """(u, the next sample's state)."""
    error = reference_rad - angle_rad
    rate = -(angle_rad - state.previous_angle_rad) / dt_s if on_measurement \
        else (error - state.previous_error_rad) / dt_s
    filtered_rate_rad_s = state.filtered_rate_rad_s
    if tau_s > 0.0:
        # First-order low-pass, backward Euler: stable for any dt.
        alpha = dt_s / (tau_s + dt_s)
        filtered_rate_rad_s += alpha * (rate - filtered_rate_rad_s)
        rate = filtered_rate_rad_s
    return kp * error + kd_s * rate, PDState(error, angle_rad, filtered_rate_rad_s)


class PDController:
    """u = kp e + kd de/dt with e = reference - angle, one channel.

    The derivative is the backward difference of the error over the sample time,
    i.e. the Euler-angle error rate, not a body rate. The state starts at 0: the vehicle is
    at rest on its (zero) reference before t = 0, so a step in the reference gives the
    derivative kick of the paper's PD.
    """

    def __init__(self, gains: PDGains = PDGains(), state: PDState = PDState()) -> None:
        self.gains = gains
        self._numbers = gains.numbers
        self.state = state

    def retune(self, gains: PDGains) -> None:
        """These gains from the next sample on; the state carries on (a ground station's PARAM_SET)."""
        self.gains = gains
        self._numbers = gains.numbers

    def prime(self, reference_rad: float, angle_rad: float) -> None:
        """Start from this operating point without a derivative kick (bumpless start)."""
        self.state = pd_primed(reference_rad, angle_rad)

    def __call__(self, reference_rad: float, angle_rad: float, dt_s: float) -> float:
        kp, kd, tau, on_measurement = self._numbers
        u, self.state = pd_law(kp, kd, tau, on_measurement, self.state, reference_rad, angle_rad, dt_s)
        return u
