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

The arguments come in named groups: the `Frame` (what is fixed for a run, or a lane), the
`ServoState` it carries from period to period, the period's `Arrivals`, and the structure's
`FlexState` (moved in place). Numba compiles the named tuples; a field read costs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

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
from plant_server.schedule import ScheduleTable, scheduled_coefficients
from plant_server.vehicle import Command, State, rk4_combined, rk4_weighted, shifted, vehicle_rhs, vehicle_rk4
from rig_support.jit import compiled, kernel

NONE = (0.0, 0.0, 0.0)


class Frame(NamedTuple):
    """What a period flies that is fixed for the run (for one lane, in the batch engine)."""

    period_s: float
    substeps: int  # RK4 steps per piece
    servo_kind: int  # SERVO_KINDS' index
    servo: ServoNumbers
    inertia: bool  # the coupling's terms (VehicleModel.coupling)
    kinematic: bool
    coefficients: tuple[float, ...]  # coefficients_of(model), the unscheduled ones held
    start_time_s: float  # the flight time at the run's start: the schedule's clock
    schedule: ScheduleTable
    disturbed: bool
    disturbance: Disturbances
    modes: np.ndarray  # (modes, MODE_COLUMNS): the structure (plant_server/flex.py), or none
    mode_schedule: np.ndarray  # the modes' parameters at the schedule's times, or none


class ServoState(NamedTuple):
    """What the servos carry from one period to the next (an ideal servo's position is its
    deflection; its velocity stays 0). `period` takes one, or a plain tuple of its fields, and
    returns a plain tuple of them: numba boxes a named tuple for Python by calling its class,
    which cost the plant 2.2 us a period (measured), so the plant's calls pass and take plain
    tuples."""

    position_rad: Command
    velocity_rad_s: Command
    acting: Command  # the command the servos follow


class Arrivals(NamedTuple):
    """The commands that take effect in a period: the first `count` rows, at their offsets
    (ascending; clipped into the period). A plain tuple of its fields will do (the plant builds
    one each period, for less than a named tuple costs)."""

    count: int
    offsets_s: np.ndarray
    commands: np.ndarray  # (rows, 3)


class FlexState(NamedTuple):
    """The structure's states, moved in place, and the space its steps work in."""

    q: np.ndarray  # per mode: displacement, its rate
    modes_now: np.ndarray  # the modes' parameters at a stage's instant (like Frame.modes)
    work: np.ndarray  # (5, len(q))


@kernel
def coefficients_at(t_s: float, frame: Frame) -> tuple[float, ...]:
    sc = frame.schedule
    return scheduled_coefficients(frame.start_time_s + t_s, frame.coefficients, sc.time_s, sc.values, sc.scheduled)


@kernel
def accelerations_at(t_s: float, frame: Frame, turbulence: tuple[float, float, float]) -> tuple[float, float, float]:
    if not frame.disturbed:
        return (0.0, 0.0, 0.0)
    return body_accelerations(t_s, frame.disturbance, turbulence)


@kernel
def _rk4_with_servos(t: float, x: State, pos: Command, vel: Command, cmd: Command, h: float, frame: Frame,
                     turbulence: tuple[float, float, float]) -> tuple[State, Command, Command, int]:
    """One RK4 step of the vehicle and the servos together (12 states)."""
    servo, inertia, kinematic = frame.servo, frame.inertia, frame.kinematic
    second_order = frame.servo_kind == SECOND_ORDER
    limit = servo.limit_rad
    h2 = 0.5 * h
    c0 = coefficients_at(t, frame)
    cm = coefficients_at(t + h2, frame)
    c1 = coefficients_at(t + h, frame)
    acc0 = accelerations_at(t, frame, turbulence)
    accm = accelerations_at(t + h2, frame, turbulence)
    acc1 = accelerations_at(t + h, frame, turbulence)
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
def flex_stage(t: float, x: State, pos: Command, vel: Command, cmd: Command, frame: Frame, c: tuple[float, ...],
               turbulence: tuple[float, float, float], modes: np.ndarray, q: np.ndarray,
               out: np.ndarray) -> tuple[State, Command, Command, int]:
    """One RK4 stage of the vehicle, the servos (when dynamic) and the structure, at the
    coefficients `c` and the modes' parameters `modes` of its instant: the rigid and servo
    derivatives returned, the modal ones into `out`."""
    servo = frame.servo
    dynamic = frame.servo_kind != IDEAL
    acc = accelerations_at(t, frame, turbulence)
    yaw, pitch = slosh_reaction(modes, q)
    acc = (acc[0], acc[1] + yaw, acc[2] + pitch)
    deflection = achieved(pos, servo.limit_rad) if dynamic else pos
    dx = vehicle_rhs(x, deflection, c, acc, frame.inertia, frame.kinematic)
    dp = dv = NONE
    f = 0
    if dynamic:
        dp, dv, f = servo_derivative(pos, vel, cmd, frame.servo_kind == SECOND_ORDER, servo)
    modal_derivative(modes, q, dx, deflection, out)
    return dx, dp, dv, f


@kernel
def _rk4_flexible(t: float, x: State, pos: Command, vel: Command, cmd: Command, h: float, frame: Frame,
                  turbulence: tuple[float, float, float], flex: FlexState) -> tuple[State, Command, Command, int]:
    """One RK4 step of the vehicle, the servos (a dynamic one's states; an ideal one held at
    `pos`) and the structure's states (flex.q, updated in place), the modes' parameters at each
    stage's instant where scheduled."""
    dynamic = frame.servo_kind != IDEAL
    q, work = flex.q, flex.work
    h2 = 0.5 * h
    c0 = coefficients_at(t, frame)
    cm = coefficients_at(t + h2, frame)
    c1 = coefficients_at(t + h, frame)
    k1, k2, k3, k4, qs = work[0], work[1], work[2], work[3], work[4]
    flight_s = frame.start_time_s + t  # the schedule's clock at the step's start
    modes, times, schedule, now = frame.modes, frame.schedule.time_s, frame.mode_schedule, flex.modes_now
    x1, p1, v1, f1 = flex_stage(t, x, pos, vel, cmd, frame, c0, turbulence,
                                modes_at(flight_s, modes, times, schedule, now), q, k1)
    for j in range(len(q)):
        qs[j] = q[j] + h2 * k1[j]
    x2, p2, v2, f2 = flex_stage(t + h2, shifted(x, x1, h2), _shift3(pos, p1, h2), _shift3(vel, v1, h2), cmd,
                                frame, cm, turbulence, modes_at(flight_s + h2, modes, times, schedule, now), qs, k2)
    for j in range(len(q)):
        qs[j] = q[j] + h2 * k2[j]
    x3, p3, v3, f3 = flex_stage(t + h2, shifted(x, x2, h2), _shift3(pos, p2, h2), _shift3(vel, v2, h2), cmd,
                                frame, cm, turbulence, modes_at(flight_s + h2, modes, times, schedule, now), qs, k3)
    for j in range(len(q)):
        qs[j] = q[j] + h * k3[j]
    x4, p4, v4, f4 = flex_stage(t + h, shifted(x, x3, h), _shift3(pos, p3, h), _shift3(vel, v3, h), cmd,
                                frame, c1, turbulence, modes_at(flight_s + h, modes, times, schedule, now), qs, k4)
    h6 = h / 6.0
    for j in range(len(q)):
        q[j] = rk4_weighted(q[j], k1[j], k2[j], k3[j], k4[j], h6)
    new_x = rk4_combined(x, x1, x2, x3, x4, h6)
    if not dynamic:
        return new_x, pos, vel, 0
    new_pos, new_vel, fc = servo_constrain(_combine3(pos, p1, p2, p3, p4, h6), _combine3(vel, v1, v2, v3, v4, h6),
                                           frame.servo)
    return new_x, new_pos, new_vel, f1 | f2 | f3 | f4 | fc


@kernel
def _shift3(a: Command, k: Command, h: float) -> Command:
    return (a[0] + h * k[0], a[1] + h * k[1], a[2] + h * k[2])


@kernel
def _combine3(a: Command, k1: Command, k2: Command, k3: Command, k4: Command, h6: float) -> Command:
    return (rk4_weighted(a[0], k1[0], k2[0], k3[0], k4[0], h6), rk4_weighted(a[1], k1[1], k2[1], k3[1], k4[1], h6),
            rk4_weighted(a[2], k1[2], k2[2], k3[2], k4[2], h6))


@kernel
def fly_piece(x: State, pos: Command, vel: Command, cmd: Command, t_s: float, length_s: float, frame: Frame,
              turbulence: tuple[float, float, float], flex: FlexState) -> tuple[State, Command, Command, int]:
    """`frame.substeps` RK4 steps over [t, t + length) with `cmd` acting (and the structure's
    states, when there are modes, in the same steps)."""
    substeps, servo_kind = frame.substeps, frame.servo_kind
    inertia, kinematic = frame.inertia, frame.kinematic
    h = length_s / substeps
    limited = 0
    if frame.modes.shape[0] > 0:
        if servo_kind == IDEAL:
            pos, limited = ideal_servo(pos, cmd, length_s, frame.servo)
        for i in range(substeps):
            x, pos, vel, f = _rk4_flexible(t_s + i * h, x, pos, vel, cmd, h, frame, turbulence, flex)
            limited |= f
        return x, pos, vel, limited
    if servo_kind == IDEAL:
        pos, limited = ideal_servo(pos, cmd, length_s, frame.servo)
        if not frame.disturbed and len(frame.schedule.time_s) == 0:  # frozen: nothing changes within the piece
            c = frame.coefficients
            for _ in range(substeps):
                x = vehicle_rk4(x, pos, h, c, c, c, NONE, NONE, NONE, inertia, kinematic)
            return x, pos, vel, limited
        for i in range(substeps):
            t0 = t_s + i * h
            x = vehicle_rk4(x, pos, h, coefficients_at(t0, frame), coefficients_at(t0 + 0.5 * h, frame),
                            coefficients_at(t0 + h, frame), accelerations_at(t0, frame, turbulence),
                            accelerations_at(t0 + 0.5 * h, frame, turbulence),
                            accelerations_at(t0 + h, frame, turbulence), inertia, kinematic)
    else:
        for i in range(substeps):
            x, pos, vel, f = _rk4_with_servos(t_s + i * h, x, pos, vel, cmd, h, frame, turbulence)
            limited |= f
    return x, pos, vel, limited


@kernel
def period(x: State, servo: ServoState, arrivals: Arrivals, t_s: float, turbulence: tuple[float, float, float],
           frame: Frame, flex: FlexState) -> tuple[State, tuple[Command, Command, Command], Command, int]:
    """Fly [t, t + T) with the arrivals taking effect at their offsets (before the first, the
    command already acting) and the structure's states advancing in place.

    Returns (state, the servos' state at the end as a tuple of ServoState's fields, the
    deflection at the end, the limited mask). An ideal servo's position is its deflection."""
    period_s = frame.period_s
    pos, vel, cmd = servo  # (a ServoState's fields)
    n_commands, offsets, commands = arrivals  # (an Arrivals' fields)
    start = 0.0
    limited = 0
    for j in range(n_commands + 1):
        end = min(period_s, max(0.0, offsets[j])) if j < n_commands else period_s
        if end > start:
            x, pos, vel, f = fly_piece(x, pos, vel, cmd, t_s + start, end - start, frame, turbulence, flex)
            limited |= f
            start = end
        if j < n_commands:
            cmd = (float(commands[j, 0]), float(commands[j, 1]), float(commands[j, 2]))
    deflection = pos if frame.servo_kind == IDEAL else achieved(pos, frame.servo.limit_rad)
    return x, (pos, vel, cmd), deflection, limited


fly_period = compiled(period)
