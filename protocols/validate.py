"""Value checks every decoded message passes before it may reach a controller or actuator.

One small function per message type: this runs for every message received, and a
generic walk over dataclass fields cost more than decoding the packet.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from protocols.messages import (
    Counters,
    Guidance,
    Heartbeat,
    Message,
    ParameterValue,
    PlantAnnouncement,
    SwingCommand,
    VehicleState,
)

# Beyond these the message is not a state of this vehicle but a fault.
MAX_ABS_ANGLE_RAD = 2.0 * math.pi
MAX_ABS_RATE_RAD_S = 1000.0

_isfinite = math.isfinite


def _finite(*values: float) -> bool:
    return all(_isfinite(v) for v in values)


def _state(m: VehicleState, _limit: float | None) -> str | None:
    if not _finite(m.phi_rad, m.psi_rad, m.theta_rad, m.w_x_rad_s, m.w_y_rad_s, m.w_z_rad_s):
        return "non_finite"
    if m.seq < 0 or m.sim_time_us < 0 or m.flags < 0:
        return "out_of_range"
    if max(abs(m.phi_rad), abs(m.psi_rad), abs(m.theta_rad)) > MAX_ABS_ANGLE_RAD or \
            max(abs(m.w_x_rad_s), abs(m.w_y_rad_s), abs(m.w_z_rad_s)) > MAX_ABS_RATE_RAD_S:
        return "out_of_range"
    return None


def _command(m: SwingCommand, limit: float | None) -> str | None:
    if not _finite(m.delta_theta_rad, m.delta_psi_rad, m.delta_phi_rad):
        return "non_finite"
    if m.state_seq < 0 or m.state_time_us < 0 or m.compute_time_us < 0 or m.flags < 0:
        return "out_of_range"
    if limit is not None and max(abs(m.delta_theta_rad), abs(m.delta_psi_rad), abs(m.delta_phi_rad)) > limit:
        return "out_of_range"
    return None


def _guidance(m: Guidance, _limit: float | None) -> str | None:
    if not _finite(m.pitch_rad, m.yaw_rad, m.roll_rad):
        return "non_finite"
    if max(abs(m.pitch_rad), abs(m.yaw_rad), abs(m.roll_rad)) > MAX_ABS_ANGLE_RAD or m.from_time_us < 0:
        return "out_of_range"
    return None


def _announcement(m: PlantAnnouncement, _limit: float | None) -> str | None:
    if not _finite(m.swing_full_scale_rad, m.rate_hz):
        return "non_finite"
    if not (m.swing_full_scale_rad > 0.0 and m.rate_hz > 0.0):
        return "out_of_range"
    return None


def _counters(m: Counters, _limit: float | None) -> str | None:
    return "out_of_range" if min(m.tx_count, m.rx_count, m.rejected_count) < 0 else None


def _heartbeat(_m: Heartbeat, _limit: float | None) -> str | None:
    return None  # enum fields: the decoders already refused values outside them


def _parameter(m: ParameterValue, _limit: float | None) -> str | None:
    if not _isfinite(m.value):
        return "non_finite"
    if not (m.name and len(m.name) <= 16 and 0 <= m.index < m.count):
        return "out_of_range"
    return None


_CHECKS: dict[type, Callable[[Any, float | None], str | None]] = {
    VehicleState: _state, SwingCommand: _command, Guidance: _guidance, PlantAnnouncement: _announcement,
    Counters: _counters, Heartbeat: _heartbeat, ParameterValue: _parameter,
}


def rejection_reason(message: Message, max_abs_deflection_rad: float | None = None) -> str | None:
    """None if the message is acceptable, else a short reason ("non_finite", "out_of_range")."""
    return _CHECKS[type(message)](message, max_abs_deflection_rad)


def guidance_problem(transport: str, pitch_rad: float, yaw_rad: float, roll_rad: float) -> tuple[str, str] | None:
    """(key, why) if the transport cannot carry these reference angles as themselves.

    MAVLink carries attitude as a quaternion: Euler angles come back unique only with the
    middle angle (yaw here) inside (-pi/2, pi/2) and the others inside [-pi, pi]; a yaw of
    2.0 rad returns as roll pi, yaw 1.14, pitch -2.14. CAN states wrap angles to [-pi, pi),
    so a reference beyond that could never be reached on the wire.
    """
    limits = {"pitch_rad": math.pi, "yaw_rad": math.pi / 2 if transport == "mavlink" else math.pi,
              "roll_rad": math.pi}
    for key, value in (("pitch_rad", pitch_rad), ("yaw_rad", yaw_rad), ("roll_rad", roll_rad)):
        limit = limits[key]
        strict = transport == "mavlink" and key == "yaw_rad"
        if abs(value) > limit or (strict and abs(value) >= limit):
            span = f"within (-{limit:.4f}, {limit:.4f})" if strict else f"within [-{limit:.4f}, {limit:.4f}]"
            return key, f"{value:g} rad cannot travel on {transport} as itself: it must be {span}"
    return None


def angles_as_carried(transport: str | None, phi_rad: float, psi_rad: float,
                      theta_rad: float) -> tuple[float, float, float]:
    """(phi, psi, theta) as the autopilot receives them over `transport`, to float64: MAVLink
    carries the attitude as a quaternion, so the angles come back from its Euler decomposition
    (theta and phi in (-pi, pi], psi in [-pi/2, pi/2]); CAN wraps each angle to [-pi, pi); the
    in-memory link (or a transport not said, None) carries them as they are. A vehicle that
    pitches past pi is seen 2 pi away."""
    if transport == "mavlink":
        from protocols.quaternion import euler_to_quaternion, quaternion_to_euler

        return quaternion_to_euler(euler_to_quaternion(phi_rad, psi_rad, theta_rad))
    if transport == "can":
        from protocols.can_codec import wrap_angle

        return wrap_angle(phi_rad), wrap_angle(psi_rad), wrap_angle(theta_rad)
    return phi_rad, psi_rad, theta_rad


def attitude_leaves_the_wire(transport: str, phi_rad: float, psi_rad: float, theta_rad: float) -> bool:
    """Whether the wire cannot carry this attitude as itself (cheap: the plant asks every period)."""
    if transport == "memory":
        return False
    half_turn = math.pi
    yaw_limit = math.pi / 2 if transport == "mavlink" else math.pi
    return abs(theta_rad) > half_turn or abs(phi_rad) > half_turn or abs(psi_rad) > yaw_limit
