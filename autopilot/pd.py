"""Classical PD controller of paper section IV.A: u = kp e + kd de/dt.

`pd_law` is the control law, written once as a kernel (rig_support/jit.py): the autopilot
runs it interpreted (numba is not needed to fly), the batch engine compiled.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@kernel
def pd_law(kp: float, kd_s: float, tau_s: float, on_measurement: bool, previous_error_rad: float,
           previous_angle_rad: float, filtered_rate_rad_s: float, reference_rad: float, angle_rad: float,
           dt_s: float) -> tuple[float, float, float, float]:
    """(u, error, angle, filtered rate): the command and the next sample's state."""
    error = reference_rad - angle_rad
    rate = -(angle_rad - previous_angle_rad) / dt_s if on_measurement else (error - previous_error_rad) / dt_s
    if tau_s > 0.0:
        # First-order low-pass, backward Euler: stable for any dt.
        alpha = dt_s / (tau_s + dt_s)
        filtered_rate_rad_s += alpha * (rate - filtered_rate_rad_s)
        rate = filtered_rate_rad_s
    return kp * error + kd_s * rate, error, angle_rad, filtered_rate_rad_s


class PDController:
    """u = kp e + kd de/dt with e = reference - angle, one channel.

    The derivative is the backward difference of the error over the sample time,
    i.e. the Euler-angle error rate, not a body rate. `previous_error_rad`
    starts at 0: the vehicle is at rest on its (zero) reference before t = 0, so a
    step in the reference gives the derivative kick of the paper's PD.
    """

    def __init__(self, gains: PDGains = PDGains(), previous_error_rad: float = 0.0,
                 previous_angle_rad: float = 0.0) -> None:
        self.gains = gains
        self._numbers = gains.numbers
        self.previous_error_rad = previous_error_rad
        self.previous_angle_rad = previous_angle_rad
        self.filtered_rate_rad_s = 0.0

    def retune(self, gains: PDGains) -> None:
        """These gains from the next sample on; the state carries on (a ground station's PARAM_SET)."""
        self.gains = gains
        self._numbers = gains.numbers

    def prime(self, reference_rad: float, angle_rad: float) -> None:
        """Start from this operating point without a derivative kick (bumpless start)."""
        self.previous_error_rad = reference_rad - angle_rad
        self.previous_angle_rad = angle_rad
        self.filtered_rate_rad_s = 0.0

    def __call__(self, reference_rad: float, angle_rad: float, dt_s: float) -> float:
        kp, kd, tau, on_measurement = self._numbers
        u, self.previous_error_rad, self.previous_angle_rad, self.filtered_rate_rad_s = pd_law(
            kp, kd, tau, on_measurement, self.previous_error_rad, self.previous_angle_rad, self.filtered_rate_rad_s,
            reference_rad, angle_rad, dt_s)
        return u
