"""The margins' hand-built linear plant (hil/margins/linear_plant.py `continuous_plant`) against the
kernels the plant flies, on every preset: A, B and C equal the Jacobians of one RK4 stage of the
plant's period (plant_server/period.py `flex_stage`: vehicle, servos, bending and slosh) and of
the sensor station (`sensed`) at the frozen-time trim, taken here by central differences.

The linear model leaves out, and says so (LEFT_OUT), the earth-rate terms and the servo's rate
limit, dead band and stop; the kernels are linearised with those off, and the earth rate's share
is checked to be as small as LEFT_OUT says (of order 1e-4 1/s).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.margins.linear_plant import continuous_plant
from plant_server.actuator import IDEAL, SECOND_ORDER, SERVO_KINDS, servo_numbers
from plant_server.disturbance import NO_DISTURBANCE
from plant_server.flex import NO_MODE_SCHEDULE, modes_at, sensed
from plant_server.period import Frame, coefficients_at, flex_stage
from plant_server.scenario import Scenario, load_scenario, preset_names
from plant_server.schedule import NO_SCHEDULE
from plant_server.vehicle import coefficients_of
from rig_support.axes import PHI, PSI, THETA, channel_angles

STEP = 1e-6  # central differences of a function that is linear near the trim up to its sines
EARTH_RATE_ORDER = 1e-4  # 1/s: what LEFT_OUT says the earth-rate terms are of


def _kernel_rhs(s: Scenario, time_s: float, earth: bool):
    """(f(z, u), g(z), n): the period's stage derivative, the sensed angles (pitch, yaw, roll) and
    the size of the stacked state z = (rigid 6, servo positions [and velocities], modal 2 per mode)."""
    act = replace(s.actuator, rate_limit_rad_s=None, dead_band_rad=0.0)
    servo = servo_numbers(act)
    kind = SERVO_KINDS.index(act.servo)
    dynamic, second_order = kind != IDEAL, kind == SECOND_ORDER
    n_servo = 0 if not dynamic else (6 if second_order else 3)
    c = coefficients_of(s.model)
    if not earth:
        c = (*c[:6], 0.0, 0.0, 0.0)
    table = NO_SCHEDULE if s.schedule is None else s.schedule.table
    start = 0.0 if s.schedule is None else s.schedule.start_time_s
    base = s.structure.numbers
    entries = {} if s.schedule is None else s.schedule.mode_values
    schedule = s.structure.scheduled(len(s.schedule.time_s), entries) if entries else NO_MODE_SCHEDULE
    frame = Frame(1.0 / s.rate_hz, 1, kind, servo, s.coupling.inertia, s.coupling.kinematic, c, start, table, False,
                  NO_DISTURBANCE, base, schedule)
    c = coefficients_at(time_s, frame)
    modes = np.array(modes_at(start + time_s, base, table.time_s, schedule, np.zeros_like(base)))
    n = 6 + n_servo + 2 * len(modes)

    def split(z):
        x = tuple(float(v) for v in z[:6])
        pos = tuple(float(v) for v in z[6:9]) if dynamic else (0.0, 0.0, 0.0)
        vel = tuple(float(v) for v in z[9:12]) if second_order else (0.0, 0.0, 0.0)
        return x, pos, vel, np.array(z[6 + n_servo:], dtype=float)

    def f(z, u):
        x, pos, vel, q = split(z)
        cmd = tuple(float(v) for v in u)
        dq = np.zeros(len(q))
        # An ideal servo's position is the command itself (the period sets it before the stage).
        dx, dp, dv, _ = flex_stage(0.0, x, pos if dynamic else cmd, vel, cmd, frame, c, (0.0, 0.0, 0.0), modes, q, dq)
        out = list(dx) + (list(dp) if dynamic else []) + (list(dv) if second_order else [])
        return np.array(out + list(dq))

    def g(z):
        x, _, _, q = split(z)
        return np.array(channel_angles(sensed(x, modes, q)))

    return f, g, n


def _jacobians(s: Scenario, time_s: float, earth: bool = False):
    f, g, n = _kernel_rhs(s, time_s, earth)
    trim = np.zeros(n)
    if s.coupling.kinematic:  # the commanded attitude, at rest
        trim[PHI], trim[PSI], trim[THETA] = s.command.roll_rad, s.command.yaw_rad, s.command.pitch_rad
    u0 = np.zeros(3)
    a, b, c = np.zeros((n, n)), np.zeros((n, 3)), np.zeros((3, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = STEP
        a[:, j] = (f(trim + e, u0) - f(trim - e, u0)) / (2 * STEP)
        c[:, j] = (g(trim + e) - g(trim - e)) / (2 * STEP)
    for j in range(3):
        e = np.zeros(3)
        e[j] = STEP
        b[:, j] = (f(trim, u0 + e) - f(trim, u0 - e)) / (2 * STEP)
    return a, b, c


def _cases():
    for name in preset_names():
        s = load_scenario(name)
        times = (0.0,) if s.schedule is None else (0.0, 0.5 * s.duration_s, s.duration_s)
        for servo in dict.fromkeys((s.actuator.servo, *SERVO_KINDS)):
            for t in times:
                yield pytest.param(name, servo, t, id=f"{name}-{servo}-t{t:g}")


@pytest.mark.parametrize(("name", "servo", "time_s"), list(_cases()))
def test_the_margins_linear_plant_is_the_kernels_jacobian(name: str, servo: str, time_s: float) -> None:
    s = load_scenario(name)
    s = replace(s, actuator=replace(s.actuator, servo=servo))
    a, b, c = continuous_plant(s, time_s)
    ja, jb, jc = _jacobians(s, time_s)
    assert a.shape == ja.shape and b.shape == jb.shape and c.shape == jc.shape  # no state more, none less
    for hand, kernel in ((a, ja), (b, jb), (c, jc)):
        assert np.all(np.abs(hand - kernel) <= 1e-6 * np.maximum(1.0, np.abs(kernel))), \
            np.max(np.abs(hand - kernel))
    # What the model leaves out by name: the earth-rate terms.
    ea, _, _ = _jacobians(s, time_s, earth=True)
    assert np.max(np.abs(ea - ja)) < EARTH_RATE_ORDER
    if s.coupling.kinematic and s.coupling.earth_rotation:
        assert np.max(np.abs(ea - ja)) > 1e-6  # the check above can see them

