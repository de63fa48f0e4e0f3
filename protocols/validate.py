"""Value checks every decoded message passes before it may reach a controller or actuator."""

from __future__ import annotations

import math
from dataclasses import fields

from protocols.messages import Guidance, Message, PlantAnnouncement, SwingCommand, VehicleState

# Beyond these the message is not a state of this vehicle but a fault.
MAX_ABS_ANGLE_RAD = 2.0 * math.pi
MAX_ABS_RATE_RAD_S = 1000.0


def rejection_reason(message: Message, max_abs_deflection_rad: float | None = None) -> str | None:
    """None if the message is acceptable, else a short reason ("non_finite", "out_of_range")."""
    for f in fields(message):
        value = getattr(message, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            return "non_finite"
        if isinstance(value, int) and value < 0:
            return "out_of_range"
    if isinstance(message, VehicleState):
        if max(abs(message.phi_rad), abs(message.psi_rad), abs(message.theta_rad)) > MAX_ABS_ANGLE_RAD:
            return "out_of_range"
        if max(abs(message.w_x_rad_s), abs(message.w_y_rad_s), abs(message.w_z_rad_s)) > MAX_ABS_RATE_RAD_S:
            return "out_of_range"
    elif isinstance(message, Guidance):
        if max(abs(v) for v in message.as_tuple()) > MAX_ABS_ANGLE_RAD:
            return "out_of_range"
    elif isinstance(message, SwingCommand):
        if max_abs_deflection_rad is not None and max(abs(v) for v in message.deltas_rad) > max_abs_deflection_rad:
            return "out_of_range"
    elif isinstance(message, PlantAnnouncement) and not (
        message.swing_full_scale_rad > 0.0 and message.rate_hz > 0.0
    ):
        return "out_of_range"
    return None
