"""The margins' hand-built linear plant (hil/margins/analysis.py `continuous_plant`) against the
kernels the plant flies, on every preset: A, B and C equal the Jacobians of the plant's own
right-hand side (vehicle, servos, bending and slosh, the sensor station) at the frozen-time trim,
taken here by central differences of the kernels themselves.

The linear model leaves out, and says so, the earth-rate terms and the servo's rate limit, dead
band and stop; the kernels are linearised with those off (and the earth rate's size is checked
against what the report says it is)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

m = pytest.importorskip("hil.margins.analysis")
pytest.importorskip("control")

from plant_server.actuator import SERVO_KINDS, achieved, servo_derivative, servo_numbers  # noqa: E402
from plant_server.flex import modal_derivative, modes_at, sensed, slosh_reaction  # noqa: E402
from plant_server.period import coefficients_at  # noqa: E402
from plant_server.scenario import Scenario, load_scenario, preset_names  # noqa: E402
from plant_server.schedule import NO_SCHEDULE  # noqa: E402
from plant_server.vehicle import coefficients_of, vehicle_rhs  # noqa: E402

STEP = 1e-6  # central differences of a function that is linear near the trim up to its sines


def _kernel_rhs(s: Scenario, time_s: float, earth: bool):
    """(f(z, u), g(z)): the plant's derivative and its sensed angles (theta, psi, phi) over the
    stacked state z = (rigid 6, servo positions [and velocities], modal 2 per mode), from the kernels."""
    act = replace(s.actuator, rate_limit_rad_s=None, dead_band_rad=0.0)
    servo = servo_numbers(act)
    kind = SERVO_KINDS.index(act.servo)
    n_servo = (0, 3, 6)[kind]
    c = coefficients_of(s.model)
    if not earth:
        c = (*c[:6], 0.0, 0.0, 0.0)
    table = NO_SCHEDULE if s.schedule is None else s.schedule.table
    start = 0.0 if s.schedule is None else s.schedule.start_time_s
    c = coefficients_at(time_s, c, start, *table)
    base = s.structure.numbers
    entries = {} if s.schedule is None else s.schedule.mode_values
    schedule = s.structure.scheduled(len(s.schedule.time_s), entries) if entries else np.zeros((0, 0, 6))
    modes = np.array(modes_at(start + time_s, base, table.time_s, schedule, np.zeros_like(base)))
    inertia, kinematic = s.coupling.inertia, s.coupling.kinematic

    def split(z):
        x = tuple(float(v) for v in z[:6])
        pos = tuple(float(v) for v in z[6:9]) if n_servo else (0.0, 0.0, 0.0)
        vel = tuple(float(v) for v in z[9:12]) if n_servo == 6 else (0.0, 0.0, 0.0)
        return x, pos, vel, np.array(z[6 + n_servo:], dtype=float)

    def f(z, u):
        x, pos, vel, q = split(z)
        cmd = tuple(float(v) for v in u)
        yaw, pitch = slosh_reaction(modes, q)
        deflection = cmd if kind == 0 else achieved(pos, servo[0])
        dx = vehicle_rhs(x, deflection, c, (0.0, yaw, pitch), inertia, kinematic)
        out = list(dx)
        if n_servo:
            dp, dv, _ = servo_derivative(pos, vel, cmd, kind == 2, servo)
            out += list(dp) + (list(dv) if n_servo == 6 else [])
        dq = np.zeros(len(q))
        modal_derivative(modes, q, dx, deflection, dq)
        return np.array(out + list(dq))

    def g(z):
        x, _, _, q = split(z)
        y = sensed(x, modes, q)
        return np.array([y[2], y[1], y[0]])

    return f, g


def _jacobians(s: Scenario, time_s: float, n: int, earth: bool = False):
    f, g = _kernel_rhs(s, time_s, earth)
    trim = np.zeros(n)
    if s.coupling.kinematic:  # the commanded attitude, at rest
        trim[0], trim[1], trim[2] = s.command.roll_rad, s.command.yaw_rad, s.command.pitch_rad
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
        for servo in dict.fromkeys((s.actuator.servo, "first_order", "second_order")):
            for t in times:
                yield pytest.param(name, servo, t, id=f"{name}-{servo}-t{t:g}")


@pytest.mark.parametrize(("name", "servo", "time_s"), list(_cases()))
def test_the_margins_linear_plant_is_the_kernels_jacobian(name: str, servo: str, time_s: float) -> None:
    s = load_scenario(name)
    s = replace(s, actuator=replace(s.actuator, servo=servo))
    a, b, c = m.continuous_plant(s, time_s)
    ja, jb, jc = _jacobians(s, time_s, a.shape[0])
    for hand, kernel in ((a, ja), (b, jb), (c, jc)):
        assert np.all(np.abs(hand - kernel) <= 1e-6 * np.maximum(1.0, np.abs(kernel))), \
            np.max(np.abs(hand - kernel))
    # What the model leaves out by name: the earth-rate terms, of order 1e-4 1/s.
    ea, _, _ = _jacobians(s, time_s, a.shape[0], earth=True)
    assert np.max(np.abs(ea - ja)) < 1e-4
    if s.coupling.kinematic and s.coupling.earth_rotation:
        assert np.max(np.abs(ea - ja)) > 1e-6  # the check above can see them
    assert not math.isnan(float(np.sum(a)))
