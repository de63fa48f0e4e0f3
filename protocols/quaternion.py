"""Euler angles of the paper <-> unit quaternion (w, x, y, z), launch frame to body.

Rotation order of the paper: theta about z, then psi about the new y, then phi
about the new x, so q = q_z(theta) q_y(psi) q_x(phi) (Hamilton product) and a pure
pitch theta is (cos theta/2, 0, 0, sin theta/2).
"""

from __future__ import annotations

import math


def euler_to_quaternion(phi_rad: float, psi_rad: float, theta_rad: float) -> tuple[float, float, float, float]:
    cz, sz = math.cos(0.5 * theta_rad), math.sin(0.5 * theta_rad)
    cy, sy = math.cos(0.5 * psi_rad), math.sin(0.5 * psi_rad)
    cx, sx = math.cos(0.5 * phi_rad), math.sin(0.5 * phi_rad)
    return (
        cz * cy * cx + sz * sy * sx,
        cz * cy * sx - sz * sy * cx,
        cz * sy * cx + sz * cy * sx,
        sz * cy * cx - cz * sy * sx,
    )


def quaternion_to_euler(q: tuple[float, float, float, float] | list[float]) -> tuple[float, float, float]:
    """(phi, psi, theta) of a quaternion; normalises first, so float32 round trips stay exact-ish."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"not a rotation quaternion: {q!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    theta = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    psi = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return (phi, psi, theta)
