"""One control period of the plant, as a kernel: the vehicle, the servos, the schedule and
the disturbances flown together, piece by piece around each command's arrival.

The scalar plant (plant_server/plant.py) calls `fly_period` compiled, once a period; the
batch engine's lane loop (hil/offline/lanes.py) calls `period` inside its own compiled
loop. Both are this one function, so a batch lane and the plant cannot drift apart.

A period [t, t + T) is cut at each command's offset: before the first, the command already
acting; after each, that command. Each piece gets `substeps` RK4 steps of its own length.
An ideal servo moves once per piece (its dead band and rate limit act over the piece); a
dynamic servo's states are integrated with the vehicle's (12 states), so the nozzle moves
within the piece. Each RK4 stage sees the coefficients and disturbances of its own instant.
"""

from __future__ import annotations

import numpy as np

from plant_server.actuator import (
    IDEAL,
    SECOND_ORDER,
    ServoNumbers,
    achieved,
    ideal_servo,
    servo_constrain,
    servo_derivative,
)
from plant_server.disturbance import Disturbances, body_accelerations
from plant_server.flex import modal_derivative, modes_at, slosh_reaction
from plant_server.schedule import scheduled_coefficients
from plant_server.vehicle import Command, State, rk4_combined, rk4_weighted, shifted, vehicle_rhs, vehicle_rk4
from rig_support.jit import compiled, kernel

NONE = (0.0, 0.0, 0.0)


@kernel
def coefficients_at(t_s: float, c: tuple[float, ...], start_time_s: float, times: np.ndarray, values: np.ndarray,
                    scheduled: np.ndarray) -> tuple[float, ...]:
    return scheduled_coefficients(start_time_s + t_s, c, times, values, scheduled)


@kernel
def accelerations_at(t_s: float, disturbed: bool, d: Disturbances,
                     turbulence: tuple[float, float, float]) -> tuple[float, float, float]:
    if not disturbed:
        return (0.0, 0.0, 0.0)
    return body_accelerations(t_s, d, turbulence)


@kernel
def _rk4_with_servos(t: float, x: State, pos: Command, vel: Command, cmd: Command, h: float, second_order: bool,
                     servo: ServoNumbers, inertia: bool, kinematic: bool, c: tuple[float, ...],
                     start_time_s: float, times: np.ndarray, values: np.ndarray, scheduled: np.ndarray,
                     disturbed: bool, d: Disturbances,
                     turbulence: tuple[float, float, float]) -> tuple[State, Command, Command, int]:
    """One RK4 step of the vehicle and the servos together (12 states)."""
    limit = servo.limit_rad
    h2 = 0.5 * h
    c0 = coefficients_at(t, c, start_time_s, times, values, scheduled)
    cm = coefficients_at(t + h2, c, start_time_s, times, values, scheduled)
    c1 = coefficients_at(t + h, c, start_time_s, times, values, scheduled)
    acc0 = accelerations_at(t, disturbed, d, turbulence)
    accm = accelerations_at(t + h2, disturbed, d, turbulence)
    acc1 = accelerations_at(t + h, disturbed, d, turbulence)
    x1 = vehicle_rhs(x, achieved(pos, limit), c0, acc0, inertia, kinematic)
    p1, v1, f1 = servo_derivative(pos, vel, cmd, second_order, servo)
    xb, pb, vb = shifted(x, x1, h2), _shift3(pos, p1, h2), _shift3(vel, v1, h2)
    x2 = vehicle_rhs(xb, achieved(pb, limit), cm, accm, inertia, kinematic)
    p2, v2, f2 = servo_derivative(pb, vb, cmd, second_order, servo)
    xc, pc, vc = shifted(x, x2, h2), _shift3(pos, p2, h2), _shift3(vel, v2, h2)
    x3 = vehicle_rhs(xc, achieved(pc, limit), cm, accm, inertia, kinematic)
    p3, v3, f3 = servo_derivative(pc, vc, cmd, second_order, servo)
    xd, pd, vd = shifted(x, x3, h), _shift3(pos, p3, h), _shift3(vel, v3, h)
    x4 = vehicle_rhs(xd, achieved(pd, limit), c1, acc1, inertia, kinematic)
    p4, v4, f4 = servo_derivative(pd, vd, cmd, second_order, servo)
    h6 = h / 6.0
    new_x = rk4_combined(x, x1, x2, x3, x4, h6)
    new_pos = _combine3(pos, p1, p2, p3, p4, h6)
    new_vel = _combine3(vel, v1, v2, v3, v4, h6)
    new_pos, new_vel, fc = servo_constrain(new_pos, new_vel, servo)
    return new_x, new_pos, new_vel, f1 | f2 | f3 | f4 | fc


@kernel
def _flex_stage(t: float, x: State, pos: Command, vel: Command, cmd: Command, dynamic: bool, second_order: bool,
                servo: ServoNumbers, inertia: bool, kinematic: bool, c: tuple[float, ...],
                disturbed: bool, d: Disturbances, turbulence: tuple[float, float, float],
                modes: np.ndarray, q: np.ndarray, out: np.ndarray) -> tuple[State, Command, Command, int]:
    """One RK4 stage of the vehicle, the servos (when dynamic) and the structure: the rigid and
    servo derivatives returned, the modal ones into `out`."""
    acc = accelerations_at(t, disturbed, d, turbulence)
    yaw, pitch = slosh_reaction(modes, q)
    acc = (acc[0], acc[1] + yaw, acc[2] + pitch)
    deflection = achieved(pos, servo.limit_rad) if dynamic else pos
    dx = vehicle_rhs(x, deflection, c, acc, inertia, kinematic)
    dp = dv = NONE
    f = 0
    if dynamic:
        dp, dv, f = servo_derivative(pos, vel, cmd, second_order, servo)
    modal_derivative(modes, q, dx, deflection, out)
    return dx, dp, dv, f


@kernel
def _rk4_flexible(t: float, x: State, pos: Command, vel: Command, cmd: Command, h: float, dynamic: bool,
                  second_order: bool, servo: ServoNumbers, inertia: bool, kinematic: bool,
                  c: tuple[float, ...], start_time_s: float, times: np.ndarray, values: np.ndarray,
                  scheduled: np.ndarray, disturbed: bool, d: Disturbances,
                  turbulence: tuple[float, float, float], modes: np.ndarray, mode_schedule: np.ndarray,
                  modes_now: np.ndarray, q: np.ndarray, work: np.ndarray) -> tuple[State, Command, Command, int]:
    """One RK4 step of the vehicle, the servos (a dynamic one's states; an ideal one held at
    `pos`) and the structure's states `q` (updated in place; `work` is (5, len(q)) scratch), the
    modes' parameters at each stage's instant where scheduled (`modes_now`: scratch)."""
    h2 = 0.5 * h
    c0 = coefficients_at(t, c, start_time_s, times, values, scheduled)
    cm = coefficients_at(t + h2, c, start_time_s, times, values, scheduled)
    c1 = coefficients_at(t + h, c, start_time_s, times, values, scheduled)
    k1, k2, k3, k4, qs = work[0], work[1], work[2], work[3], work[4]
    x1, p1, v1, f1 = _flex_stage(t, x, pos, vel, cmd, dynamic, second_order, servo, inertia, kinematic, c0,
                                 disturbed, d, turbulence,
                                 modes_at(start_time_s + t, modes, times, mode_schedule, modes_now), q, k1)
    for j in range(len(q)):
        qs[j] = q[j] + h2 * k1[j]
    x2, p2, v2, f2 = _flex_stage(t + h2, shifted(x, x1, h2), _shift3(pos, p1, h2), _shift3(vel, v1, h2), cmd,
                                 dynamic, second_order, servo, inertia, kinematic, cm, disturbed, d, turbulence,
                                 modes_at(start_time_s + t + h2, modes, times, mode_schedule, modes_now), qs, k2)
    for j in range(len(q)):
        qs[j] = q[j] + h2 * k2[j]
    x3, p3, v3, f3 = _flex_stage(t + h2, shifted(x, x2, h2), _shift3(pos, p2, h2), _shift3(vel, v2, h2), cmd,
                                 dynamic, second_order, servo, inertia, kinematic, cm, disturbed, d, turbulence,
                                 modes_at(start_time_s + t + h2, modes, times, mode_schedule, modes_now), qs, k3)
    for j in range(len(q)):
        qs[j] = q[j] + h * k3[j]
    x4, p4, v4, f4 = _flex_stage(t + h, shifted(x, x3, h), _shift3(pos, p3, h), _shift3(vel, v3, h), cmd,
                                 dynamic, second_order, servo, inertia, kinematic, c1, disturbed, d, turbulence,
                                 modes_at(start_time_s + t + h, modes, times, mode_schedule, modes_now), qs, k4)
    h6 = h / 6.0
    for j in range(len(q)):
        q[j] = rk4_weighted(q[j], k1[j], k2[j], k3[j], k4[j], h6)
    new_x = rk4_combined(x, x1, x2, x3, x4, h6)
    if not dynamic:
        return new_x, pos, vel, 0
    new_pos, new_vel, fc = servo_constrain(_combine3(pos, p1, p2, p3, p4, h6), _combine3(vel, v1, v2, v3, v4, h6),
                                           servo)
    return new_x, new_pos, new_vel, f1 | f2 | f3 | f4 | fc


@kernel
def _shift3(a: Command, k: Command, h: float) -> Command:
    return (a[0] + h * k[0], a[1] + h * k[1], a[2] + h * k[2])


@kernel
def _combine3(a: Command, k1: Command, k2: Command, k3: Command, k4: Command, h6: float) -> Command:
    return (rk4_weighted(a[0], k1[0], k2[0], k3[0], k4[0], h6), rk4_weighted(a[1], k1[1], k2[1], k3[1], k4[1], h6),
            rk4_weighted(a[2], k1[2], k2[2], k3[2], k4[2], h6))


@kernel
def fly_piece(x: State, pos: Command, vel: Command, cmd: Command, t_s: float, length_s: float, substeps: int,
              servo_kind: int, servo: ServoNumbers, inertia: bool, kinematic: bool, c: tuple[float, ...],
              start_time_s: float, times: np.ndarray, values: np.ndarray, scheduled: np.ndarray, disturbed: bool,
              d: Disturbances, turbulence: tuple[float, float, float], modes: np.ndarray,
              mode_schedule: np.ndarray, modes_now: np.ndarray, q: np.ndarray,
              work: np.ndarray) -> tuple[State, Command, Command, int]:
    """`substeps` RK4 steps over [t, t + length) with `cmd` acting (and the structure's states
    `q`, when there are `modes`, in the same steps)."""
    h = length_s / substeps
    limited = 0
    if modes.shape[0] > 0:
        dynamic = servo_kind != IDEAL
        if not dynamic:
            pos, limited = ideal_servo(pos, cmd, length_s, servo)
        for i in range(substeps):
            x, pos, vel, f = _rk4_flexible(t_s + i * h, x, pos, vel, cmd, h, dynamic, servo_kind == SECOND_ORDER,
                                           servo, inertia, kinematic, c, start_time_s, times, values, scheduled,
                                           disturbed, d, turbulence, modes, mode_schedule, modes_now, q, work)
            limited |= f
        return x, pos, vel, limited
    if servo_kind == IDEAL:
        pos, limited = ideal_servo(pos, cmd, length_s, servo)
        if not disturbed and len(times) == 0:  # the frozen model: nothing changes within the piece
            for _ in range(substeps):
                x = vehicle_rk4(x, pos, h, c, c, c, NONE, NONE, NONE, inertia, kinematic)
            return x, pos, vel, limited
        for i in range(substeps):
            t0 = t_s + i * h
            x = vehicle_rk4(x, pos, h, coefficients_at(t0, c, start_time_s, times, values, scheduled),
                            coefficients_at(t0 + 0.5 * h, c, start_time_s, times, values, scheduled),
                            coefficients_at(t0 + h, c, start_time_s, times, values, scheduled),
                            accelerations_at(t0, disturbed, d, turbulence),
                            accelerations_at(t0 + 0.5 * h, disturbed, d, turbulence),
                            accelerations_at(t0 + h, disturbed, d, turbulence), inertia, kinematic)
    else:
        for i in range(substeps):
            x, pos, vel, f = _rk4_with_servos(t_s + i * h, x, pos, vel, cmd, h, servo_kind == SECOND_ORDER, servo,
                                              inertia, kinematic, c, start_time_s, times, values, scheduled,
                                              disturbed, d, turbulence)
            limited |= f
    return x, pos, vel, limited


@kernel
def period(x: State, pos: Command, vel: Command, acting: Command, offsets: np.ndarray, commands: np.ndarray,
           n_commands: int, t_s: float, period_s: float, substeps: int, servo_kind: int, servo: ServoNumbers,
           inertia: bool, kinematic: bool, c: tuple[float, ...], start_time_s: float, times: np.ndarray,
           values: np.ndarray, scheduled: np.ndarray, disturbed: bool, d: Disturbances,
           turbulence: tuple[float, float, float], modes: np.ndarray, mode_schedule: np.ndarray,
           modes_now: np.ndarray, q: np.ndarray,
           work: np.ndarray) -> tuple[State, Command, Command, Command, Command, int]:
    """Fly [t, t + T) with the first `n_commands` of (offsets[j], commands[j]) taking effect
    at their offsets (ascending; clipped into the period; before the first, `acting`). The
    structure's states `q` (plant_server/flex.py; none without `modes`) advance in place, its
    parameters interpolated in `mode_schedule` (the coefficient schedule's `times`) where scheduled.

    Returns (state, servo position, servo velocity, deflection at the end, command acting at
    the end, limited mask). An ideal servo's position is its deflection."""
    start = 0.0
    cmd = acting
    limited = 0
    for j in range(n_commands + 1):
        end = min(period_s, max(0.0, offsets[j])) if j < n_commands else period_s
        if end > start:
            x, pos, vel, f = fly_piece(x, pos, vel, cmd, t_s + start, end - start, substeps, servo_kind, servo,
                                       inertia, kinematic, c, start_time_s, times, values, scheduled, disturbed, d,
                                       turbulence, modes, mode_schedule, modes_now, q, work)
            limited |= f
            start = end
        if j < n_commands:
            cmd = (float(commands[j, 0]), float(commands[j, 1]), float(commands[j, 2]))
    deflection = pos if servo_kind == IDEAL else achieved(pos, servo.limit_rad)
    return x, pos, vel, deflection, cmd, limited


fly_period = compiled(period)
