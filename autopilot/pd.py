"""Classical PD controller of paper section IV.A: u = kp e + kd de/dt."""

from __future__ import annotations

from dataclasses import dataclass

PAPER_KP = 5.84
PAPER_KD_S = 0.351


@dataclass(frozen=True)
class PDGains:
    kp: float = PAPER_KP
    kd_s: float = PAPER_KD_S
    # Options a real autopilot would use; both off in the paper preset.
    derivative_filter_tau_s: float = 0.0
    derivative_on_measurement: bool = False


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
        self.previous_error_rad = previous_error_rad
        self.previous_angle_rad = previous_angle_rad
        self.filtered_rate_rad_s = 0.0

    def prime(self, reference_rad: float, angle_rad: float) -> None:
        """Start from this operating point without a derivative kick (bumpless start)."""
        self.previous_error_rad = reference_rad - angle_rad
        self.previous_angle_rad = angle_rad
        self.filtered_rate_rad_s = 0.0

    def __call__(self, reference_rad: float, angle_rad: float, dt_s: float) -> float:
        g = self.gains
        error = reference_rad - angle_rad
        if g.derivative_on_measurement:
            rate = -(angle_rad - self.previous_angle_rad) / dt_s
        else:
            rate = (error - self.previous_error_rad) / dt_s
        if g.derivative_filter_tau_s > 0.0:
            # First-order low-pass, backward Euler: stable for any dt.
            alpha = dt_s / (g.derivative_filter_tau_s + dt_s)
            self.filtered_rate_rad_s += alpha * (rate - self.filtered_rate_rad_s)
            rate = self.filtered_rate_rad_s
        self.previous_error_rad = error
        self.previous_angle_rad = angle_rad
        return g.kp * error + g.kd_s * rate
