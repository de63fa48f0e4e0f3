"""The flexible vehicle (plant_server/flex.py): bending modes against their closed form and
scipy, a mode the sensors cannot see changes nothing, slosh against its transfer function,
batch lanes against the scalar loop, and bad input refused with one line naming the key."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from autopilot.attitude import AutopilotConfig
from autopilot.config import load_autopilot_config
from hil.cli import main as hil_main
from hil.offline.batch import simulate_batch
from hil.offline.simulate import simulate
from plant_server.flex import BendingMode, SloshMode, Structure
from plant_server.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PD_FLEX = str(ROOT / "autopilot" / "configs" / "pd-flexible-flight.toml")


def _step_plant(structure: Structure, substeps: int = 4, rate_hz: float = 1000.0):
    s = replace(load_scenario("paper-nominal"), structure=structure, physics_substeps=substeps, rate_hz=rate_hz)
    return s.plant()


@pytest.mark.parametrize("zeta", [0.0, 0.005, 0.02])
def test_a_mode_driven_by_a_step_of_swing_equals_its_closed_form_and_scipy(zeta):
    w, g, sigma, delta = 30.0, 900.0, 0.15, 0.01
    plant = _step_plant(Structure((BendingMode("pitch", w, zeta, g, sigma),)))
    n = 2000
    eta = np.empty(n + 1)
    sensed_minus_rigid = np.empty(n + 1)
    for k in range(n + 1):
        eta[k] = plant.modal_state[0]
        sensed_minus_rigid[k] = plant.measure()[2] - plant.state[2]
        if k < n:
            plant.step((delta, 0.0, 0.0))
    t = np.arange(n + 1) / 1000.0
    wd = w * math.sqrt(1.0 - zeta * zeta)
    closed = g * delta / w**2 * (1.0 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2)
                                                                 * np.sin(wd * t)))
    assert np.max(np.abs(eta - closed)) < 1e-9
    _, scipy_eta = signal.step(([g * delta], [1.0, 2.0 * zeta * w, w * w]), T=t)
    assert np.max(np.abs(eta - scipy_eta)) < 1e-9
    # The sensors read the slope times the displacement on top of the rigid angle.
    assert np.max(np.abs(sensed_minus_rigid - sigma * eta)) < 1e-15


def test_a_mode_the_sensors_cannot_see_changes_nothing_they_read():
    base = load_scenario("realistic-flight")
    blind = replace(base, structure=Structure((BendingMode("pitch", 140.0, 0.005, 300.0, 0.0),
                                               BendingMode("yaw", 380.0, 0.005, 100.0, 0.0))))
    cfg = AutopilotConfig("pd")
    a, b = simulate(base, cfg), simulate(blind, cfg)
    assert np.array_equal(a.measured, b.measured)
    assert np.array_equal(a.state, b.state)
    assert np.array_equal(a.command, b.command)


def test_slosh_in_pitch_equals_its_transfer_function():
    """theta / delta = b D_s / ((s^2 + a1 s + a0) D_s + mu w^2 s^2), D_s = s^2 + 2 zeta w s + w^2:
    the torque-coupled form solved by hand, flown under a held swing."""
    w, zeta, mu = 8.0, 0.01, 0.05
    plant = _step_plant(Structure(slosh=(SloshMode("pitch", w, zeta, mu),)))
    p = plant.model.params
    a0, a1, b = p.pitch_stiffness_per_s2, p.pitch_damping_per_s, p.pitch_control_per_s2
    ds = np.array([1.0, 2 * zeta * w, w * w])
    num = b * ds
    den = np.polyadd(np.polymul([1.0, a1, a0], ds), [mu * w * w, 0.0, 0.0])
    n, delta = 2000, 0.01
    theta = np.empty(n + 1)
    for k in range(n + 1):
        theta[k] = plant.state[2]
        if k < n:
            plant.step((delta, 0.0, 0.0))
    t = np.arange(n + 1) / 1000.0
    _, expected = signal.step((delta * num, den), T=t)
    assert np.max(np.abs(theta - expected)) < 1e-9


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_batch_lanes_equal_the_scalar_loop_on_flexible_flight_with_filters(controller):
    s = load_scenario("flexible-flight")
    cfg = load_autopilot_config(PD_FLEX, controller)
    detuned = replace(s, structure=Structure(tuple(replace(m, frequency_rad_s=m.frequency_rad_s * 1.1,
                                                           slope_at_sensor=m.slope_at_sensor * 0.9)
                                                   for m in s.structure.bending), s.structure.slosh))
    scenarios = [s, detuned]
    run = simulate_batch(scenarios, [cfg, AutopilotConfig(controller)], keep_trajectories=True)
    for lane, (sc, c) in enumerate(zip(scenarios, [cfg, AutopilotConfig(controller)])):
        scalar = simulate(sc, c)
        assert np.max(np.abs(run.angles[:, lane, :] - scalar.state[:, :3])) < 1e-9
        for ch, metrics in scalar.metrics().items():
            for name, value in metrics.items():
                got = run.metrics[lane][f"{ch}.{name}"]
                assert value is None or abs(got - value) <= 1e-9 * max(1.0, abs(value)), (lane, ch, name)
        for ch, rate in scalar.structure_growth(sc.rate_hz, ("pitch", "yaw")).items():
            assert abs(run.metrics[lane][f"{ch}.bending_growth_per_s"] - rate) <= 1e-9, (lane, ch)


def test_without_its_filter_the_first_mode_grows_and_with_it_it_does_not():
    s = load_scenario("flexible-flight")
    bare = simulate(s, AutopilotConfig("pd")).structure_growth(s.rate_hz, ("pitch", "yaw"))
    filtered = simulate(s, load_autopilot_config(PD_FLEX, "pd")).structure_growth(s.rate_hz, ("pitch", "yaw"))
    # The unfiltered loop's pole is |z| = 1.0012 a period: 1.2 1/s.
    assert all(r > 0.6 for r in bare.values()), bare
    assert all(r < 0.0 for r in filtered.values()), filtered


BAD_SCENARIOS = [
    ("[vehicle.bending.pitch]\nfrequency_rad_s = [-140.0]\ndamping_ratio = [0.005]\nmodal_gain_per_s2 = [1.0]\n"
     "slope_at_sensor = [0.1]\n", "frequency_rad_s"),
    ("[vehicle.bending.pitch]\nfrequency_rad_s = [140.0]\ndamping_ratio = [-0.005]\nmodal_gain_per_s2 = [1.0]\n"
     "slope_at_sensor = [0.1]\n", "damping_ratio"),
    ("[vehicle.bending.pitch]\nfrequency_rad_s = [140.0, 380.0]\ndamping_ratio = [0.005]\n"
     "modal_gain_per_s2 = [1.0, 1.0]\nslope_at_sensor = [0.1, 0.1]\n", "damping_ratio"),
    ("[vehicle.slosh.roll]\nfrequency_rad_s = [8.0]\ndamping_ratio = [0.01]\nmass_ratio = [0.05]\n",
     "vehicle.slosh.roll"),
]


@pytest.mark.parametrize("text, key", BAD_SCENARIOS)
def test_a_bad_structure_is_one_line_naming_the_key(tmp_path, capsys, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert hil_main(["simulate", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err, err


BAD_FILTERS = [
    ('[[filters.pitch]]\nkind = "notch"\nfrequency_rad_s = 4000.0\ndepth_db = 20.0\nwidth = 0.2\n', "Nyquist"),
    ('[[filters.pitch]]\nkind = "band_stop"\n', "kind"),
    ('[[filters.yaw]]\nkind = "low_pass"\nfrequency_rad_s = 80.0\n', "damping_ratio"),
    ('[[filters.roll]]\nkind = "raw"\nb = [1.0, 0.0, 0.0]\na = [1.0, -2.5, 1.5]\n', "unit circle"),
]


@pytest.mark.parametrize("text, key", BAD_FILTERS)
def test_a_bad_filter_is_one_line_naming_the_key(tmp_path, capsys, text, key):
    path = tmp_path / "filters.toml"
    path.write_text(text)
    assert hil_main(["simulate", "--scenario", "flexible-flight", "--controller", "pd", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err, err


SCHEDULED_MODE = '"bending.pitch.frequency_rad_s[0]" = [120.0, 140.0, 160.0]'


def _scheduled(text_edit: str = SCHEDULED_MODE):
    import tomllib

    from plant_server.scenario import scenario_from_dict

    text = (ROOT / "scenarios" / "flexible-flight.toml").read_text()
    return scenario_from_dict(tomllib.loads(text.replace("start_time_s = 38.0", "start_time_s = 38.0\n" + text_edit)),
                              "scheduled.toml")


def test_a_scheduled_mode_follows_its_schedule_as_an_ode_solver_does():
    """The first mode's frequency moving linearly along the flight (30 to 60 rad/s over 1 s here),
    flown under a held swing, against scipy's solve_ivp of the same time-varying equation."""
    from scipy.integrate import solve_ivp

    from plant_server.schedule import CoefficientSchedule

    g, zeta, sigma, delta = 900.0, 0.01, 0.15, 0.01
    schedule = CoefficientSchedule((0.0, 1.0), {}, 0.0, {("bending", "pitch", 0, "frequency_rad_s"): (30.0, 60.0)})
    s = replace(load_scenario("paper-nominal"), physics_substeps=4, schedule=schedule,
                structure=Structure((BendingMode("pitch", 30.0, zeta, g, sigma),)))
    plant = s.plant()
    n = 1500
    eta = np.empty(n + 1)
    for k in range(n + 1):
        eta[k] = plant.modal_state[0]
        if k < n:
            plant.step((delta, 0.0, 0.0))

    def rhs(t, y):
        w = np.interp(t, [0.0, 1.0], [30.0, 60.0])  # held beyond the table's end
        return [y[1], g * delta - 2 * zeta * w * y[1] - w * w * y[0]]

    t = np.arange(n + 1) / 1000.0
    ref = solve_ivp(rhs, (0.0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-12, atol=1e-14, max_step=1e-3).y[0]
    assert np.max(np.abs(eta - ref)) < 1e-9


def test_a_schedule_that_holds_a_mode_changes_nothing_and_one_that_moves_it_is_flown_by_the_lanes():
    base = load_scenario("flexible-flight")
    held = _scheduled('"bending.pitch.frequency_rad_s[0]" = [140.0, 140.0, 140.0]')
    cfg = load_autopilot_config(PD_FLEX, "pd")
    a, b = simulate(base, cfg), simulate(held, cfg)
    assert np.array_equal(a.state, b.state) and np.array_equal(a.measured, b.measured)
    moving = _scheduled()
    run = simulate_batch([moving, moving], [cfg, AutopilotConfig("pd")], keep_trajectories=True)
    for lane, c in enumerate([cfg, AutopilotConfig("pd")]):
        scalar = simulate(moving, c)
        assert np.max(np.abs(run.angles[:, lane, :] - scalar.state[:, :3])) < 1e-9
    assert not np.array_equal(simulate(moving, cfg).measured, a.measured)


def test_the_margins_judge_each_schedule_point_at_its_own_mode_frequency():
    from hil.margins import analysis as m

    rows = m.analyse(_scheduled(), load_autopilot_config(PD_FLEX, "pd"), with_radius=False)
    first = {r["point"]: next(md for md in r["modes"] if md["kind"] == "bending")["frequency_rad_s"]
             for r in rows if r["channel"] == "pitch"}
    assert first == {"flight t = 30 s": 120.0, "flight t = 38 s": 140.0, "flight t = 46 s": 160.0}


@pytest.mark.parametrize("edit, key", [
    ('"bending.pitch.frequency_rad_s[3]" = [1.0, 2.0, 3.0]', "bending.pitch.frequency_rad_s[3]"),
    ('"bending.pitch.damping_ratio[0]" = [-0.1, 0.0, 0.0]', "damping_ratio[0]"),
    ('"bending.pitch.frequency_rad_s[0]" = [1.0, 2.0]', "frequency_rad_s[0]"),
])
def test_a_bad_scheduled_mode_is_one_line_naming_the_key(edit, key):
    from plant_server.scenario import ScenarioError

    with pytest.raises(ScenarioError) as exc:
        _scheduled(edit)
    assert key in str(exc.value) and "\n" not in str(exc.value)
