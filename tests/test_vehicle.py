"""Physics: independence, coupling, earth rotation, RK4 order, domain, saturation."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autopilot.attitude import AutopilotConfig
from hil.offline.simulate import simulate
from plant_server.actuator import ActuatorConfig, SwingLimiter
from plant_server.plant import Plant
from plant_server.scenario import load_scenario
from plant_server.vehicle import (
    EARTH_RATE_RAD_S,
    CouplingConfig,
    ModelDomainError,
    VehicleModel,
    VehicleParams,
    check_domain,
    coefficients_of,
    earth_rate_launch_frame,
    launch_to_body_matrix,
    vehicle_rhs,
    vehicle_rk4,
)

COUPLED = VehicleModel(VehicleParams(), CouplingConfig(inertia=True, kinematic=True, earth_rotation=True))
NONE = (0.0, 0.0, 0.0)


def rhs(model: VehicleModel, state, command):
    """The model's state derivative under a held command, undisturbed."""
    return vehicle_rhs(state, command, coefficients_of(model), NONE, model.coupling.inertia, model.coupling.kinematic)


def advance(model: VehicleModel, state, command, period_s: float, substeps: int = 1):
    """One period of `substeps` RK4 steps of the frozen model under a held command (ModelDomainError
    outside the model's domain)."""
    c, h = coefficients_of(model), period_s / substeps
    for _ in range(substeps):
        state = vehicle_rk4(state, command, h, c, c, c, NONE, NONE, NONE, model.coupling.inertia,
                            model.coupling.kinematic)
    check_domain(state)
    return state


def _with_command(scenario, yaw, roll):
    return replace(scenario, command=replace(scenario.command, yaw_rad=yaw, roll_rad=roll))


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_channels_independent_without_coupling(controller):
    nominal = load_scenario("paper-nominal")
    alone = simulate(nominal, AutopilotConfig(controller))
    busy = simulate(_with_command(nominal, 0.7, 0.4), AutopilotConfig(controller))
    np.testing.assert_array_equal(alone.angle("pitch"), busy.angle("pitch"))
    assert np.max(np.abs(busy.angle("yaw"))) > 0.5 and np.max(np.abs(busy.angle("roll"))) > 0.3


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_coupling_with_zero_roll_and_yaw_leaves_pitch_nominal(controller):
    nominal = load_scenario("paper-nominal")
    coupled = _with_command(load_scenario("paper-coupled"), 0.0, 0.0)
    no_earth = replace(coupled, coupling=replace(coupled.coupling, earth_rotation=False))
    ref = simulate(nominal, AutopilotConfig(controller)).angle("pitch")
    np.testing.assert_array_equal(simulate(no_earth, AutopilotConfig(controller)).angle("pitch"), ref)
    with_earth = simulate(coupled, AutopilotConfig(controller)).angle("pitch")
    assert np.max(np.abs(with_earth - ref)) < 1e-5


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_earth_rotation_is_kept_but_tiny(controller):
    coupled = load_scenario("paper-coupled")
    off = replace(coupled, coupling=replace(coupled.coupling, earth_rotation=False))
    delta = np.abs(simulate(coupled, AutopilotConfig(controller)).angle("pitch")
                   - simulate(off, AutopilotConfig(controller)).angle("pitch"))
    assert 0.0 < delta.max() < 1e-5


def test_coupling_changes_pitch_when_roll_and_yaw_move():
    coupled = load_scenario("paper-coupled")
    nominal = load_scenario("paper-nominal")
    for c in ("pd", "fuzzy"):
        d = simulate(coupled, AutopilotConfig(c)).angle("pitch") - simulate(nominal, AutopilotConfig(c)).angle("pitch")
        assert np.max(np.abs(d)) > 0.01


def test_earth_rate_components():
    a, b = math.radians(90.0), math.radians(32.0)
    w = earth_rate_launch_frame(a, b)
    assert math.hypot(*w) == pytest.approx(EARTH_RATE_RAD_S, rel=1e-12)
    # l13 = cos A cos B, l23 = sin B, l33 = -sin A cos B (paper section III.B)
    assert w == pytest.approx((0.0, EARTH_RATE_RAD_S * math.sin(b), -EARTH_RATE_RAD_S * math.cos(b)), abs=1e-20)


def test_launch_to_body_matrix_matches_scipy_rotation_order():
    rng = np.random.default_rng(1)
    for phi, psi, theta in rng.uniform(-1.2, 1.2, size=(50, 3)):
        # Body axes = launch axes turned by theta about z, then psi about y', then phi about x''.
        active = Rotation.from_euler("ZYX", [theta, psi, phi]).as_matrix()
        np.testing.assert_allclose(np.array(launch_to_body_matrix(phi, psi, theta)), active.T, atol=1e-12)


def test_inertia_coupling_is_eulers_equation():
    ratio = 0.2
    model = VehicleModel(VehicleParams(ix_over_ic=ratio), CouplingConfig(inertia=True))
    rng = np.random.default_rng(2)
    inertia = np.diag([ratio, 1.0, 1.0])  # in units of I_c
    for _ in range(50):
        state = tuple(rng.uniform(-2, 2, 6))
        command = tuple(rng.uniform(-1, 1, 3))
        uncoupled = rhs(VehicleModel(VehicleParams(ix_over_ic=ratio)), state, command)
        w = np.array(state[3:])
        moment = inertia @ np.array(uncoupled[3:])  # M = I w' without gyroscopic terms
        expected = np.linalg.solve(inertia, moment - np.cross(w, inertia @ w))
        np.testing.assert_allclose(rhs(model, state, command)[3:], expected, atol=1e-12)


def test_kinematic_coupling_inverts_paper_eq_29():
    model = VehicleModel(VehicleParams(), CouplingConfig(kinematic=True))
    rng = np.random.default_rng(3)
    for _ in range(50):
        phi, psi, theta = rng.uniform(-1.2, 1.2, 3)
        w = rng.uniform(-3, 3, 3)
        dphi, dpsi, dtheta = rhs(model, (phi, psi, theta, *w), (0.0, 0.0, 0.0))[:3]
        rebuilt = (
            dphi - dtheta * math.sin(psi),
            dpsi * math.cos(phi) + dtheta * math.sin(phi) * math.cos(psi),
            -dpsi * math.sin(phi) + dtheta * math.cos(phi) * math.cos(psi),
        )
        np.testing.assert_allclose(rebuilt, w, atol=1e-12)


def test_rk4_converges_at_fourth_order():
    state = (0.3, 0.2, 0.5, 1.5, -2.0, 3.0)
    command = (0.4, -0.2, 0.3)
    duration = 0.5

    def run(steps):
        return np.array(advance(COUPLED, state, command, duration, substeps=steps))

    reference = run(4096)
    e1 = np.max(np.abs(run(16) - reference))
    e2 = np.max(np.abs(run(32) - reference))
    e3 = np.max(np.abs(run(64) - reference))
    assert 12.0 < e1 / e2 < 20.0 and 12.0 < e2 / e3 < 20.0  # 2^4 = 16


def test_domain_errors():
    with pytest.raises(ModelDomainError, match="non-finite"):
        advance(COUPLED, (0.0,) * 6, (math.nan, 0.0, 0.0), 1e-3)
    with pytest.raises(ModelDomainError, match="cos psi"):
        advance(COUPLED, (0.0, 1.6, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1e-3)


def test_saturation_is_counted_per_channel():
    limiter = SwingLimiter(0.2)
    assert limiter((0.5, -0.1, -3.0)) == (0.2, -0.1, -0.2)
    assert limiter((0.1, 0.25, 0.0)) == (0.1, 0.2, 0.0)
    assert limiter.saturation_counts == {"pitch": 1, "yaw": 1, "roll": 1}
    with pytest.raises(ValueError):
        SwingLimiter(0.0)


def test_realistic_preset_saturates_and_counts():
    tr = simulate(load_scenario("realistic-gimbal"), AutopilotConfig("pd"))
    assert np.max(np.abs(tr.command)) == pytest.approx(0.1745)
    assert tr.saturation_counts["pitch"] > 0


def test_plant_time_has_no_drift():
    plant = Plant(COUPLED, rate_hz=1000.0, actuator=ActuatorConfig(swing_limit_rad=1.0))
    for _ in range(3000):
        plant.step((0.0, 0.0, 0.0))
    assert plant.time_s == 3.0


def test_inlined_earth_rate_correction_is_launch_to_body_matrix():
    """rhs inlines L_bl for speed; it must be the same L_bl that matches scipy above."""
    big = CouplingConfig(kinematic=True, earth_rotation=True)
    model = VehicleModel(VehicleParams(), big)
    bare = VehicleModel(VehicleParams(), CouplingConfig(kinematic=True))
    e = np.array(model.earth_rate_launch)
    rng = np.random.default_rng(4)
    for _ in range(50):
        phi, psi, theta = rng.uniform(-1.2, 1.2, 3)
        w = rng.uniform(-3, 3, 3)
        w_rel = w - np.array(launch_to_body_matrix(phi, psi, theta)) @ e
        expected = rhs(bare, (phi, psi, theta, *w_rel), (0.0, 0.0, 0.0))[:3]
        np.testing.assert_allclose(rhs(model, (phi, psi, theta, *w), (0.0, 0.0, 0.0))[:3], expected, atol=1e-15)
