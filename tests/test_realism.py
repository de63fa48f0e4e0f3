"""Hardware realism in the plant: servos, sensors, disturbances, coefficient schedules.
Each against an independent reference: closed forms, python-control, scipy's solve_ivp,
the statistics of the configured noise."""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import control as ct
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from hil.cli import main as hil_main
from hil.offline.simulate import record_offline, simulate
from logs.recorder import Recorder
from logs.recording import read_recording
from plant_server.actuator import ActuatorConfig
from plant_server.disturbance import AxisDisturbance, Disturbance, DisturbanceConfig, body_accelerations
from plant_server.plant import Plant
from plant_server.scenario import ScenarioError, load_scenario, scenario_from_dict
from plant_server.schedule import CoefficientSchedule
from plant_server.sensors import SensorConfig, Sensors
from plant_server.server import PlantServer, ServerConfig
from plant_server.vehicle import VehicleModel, VehicleParams
from protocols.memory import MemoryLink

RATE_HZ = 1000.0
T = 1.0 / RATE_HZ
PAPER = VehicleParams()


def servo_plant(**actuator) -> Plant:
    return Plant(VehicleModel(), RATE_HZ, ActuatorConfig(**{"swing_limit_rad": 400.0, **actuator}))


def response(plant: Plant, command: tuple[float, float, float], n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        plant.step(command)
        out.append(plant.applied)
    return np.array(out)


# -- everything off is the paper, bit for bit ----------------------------------------------------
@pytest.mark.parametrize("name", ["paper-nominal", "paper-coupled", "realistic-gimbal"])
@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_every_effect_present_but_zero_gives_the_paper_numbers_bit_for_bit(name, controller):
    """The general path (explicit ideal servo, a one-row schedule of the frozen values, zero
    disturbance) reproduces the paper path exactly: the presets' numbers did not move."""
    s = load_scenario(name)
    assert s.plant().paper
    one_row = CoefficientSchedule((38.0,), {k: (getattr(s.vehicle, k),) for k in (
        "pitch_stiffness_per_s2", "pitch_damping_per_s", "pitch_control_per_s2", "roll_damping_per_s",
        "roll_control_per_s2")}, 38.0)
    general = replace(s, schedule=one_row, disturbance=DisturbanceConfig(seed=3))
    assert not general.plant().paper
    a, b = simulate(s, AutopilotConfig(controller)), simulate(general, AutopilotConfig(controller))
    assert np.array_equal(a.state, b.state) and np.array_equal(a.command, b.command)


# -- servos ----------------------------------------------------------------------------------------
def test_first_order_servo_small_step_is_the_analytic_exponential():
    tau, step = 0.01, 0.01
    got = response(servo_plant(servo="first_order", servo_time_constant_s=tau), (step, 0.0, -step), 200)
    t = np.arange(1, 201) * T
    expected = step * (1.0 - np.exp(-t / tau))
    # RK4's own error: per step |R(z) - e^-z| ~ z^5/120 with z = T/tau = 0.1, about 1e-6 of
    # the step once accumulated; a wrong servo misses by orders of magnitude more.
    np.testing.assert_allclose(got[:, 0], expected, rtol=0, atol=2e-6 * step)
    np.testing.assert_allclose(got[:, 2], -expected, rtol=0, atol=2e-6 * step)


def test_second_order_servo_small_step_is_the_analytic_underdamped_response():
    wn, zeta, step = 70.0, 0.7, 0.01
    got = response(servo_plant(servo="second_order", servo_natural_frequency_rad_s=wn, servo_damping_ratio=zeta),
                   (step, 0.0, 0.0), 300)
    t = np.arange(1, 301) * T
    wd = wn * math.sqrt(1 - zeta**2)
    expected = step * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)))
    np.testing.assert_allclose(got[:, 0], expected, rtol=0, atol=1e-8)


@pytest.mark.parametrize("servo", ["ideal", "first_order", "second_order"])
def test_a_large_step_under_a_rate_limit_ramps_at_exactly_the_limit(servo):
    rate = 2.0
    plant = servo_plant(servo=servo, rate_limit_rad_s=rate)
    got = response(plant, (1.0, 0.0, 0.0), 300)[:, 0]
    ramp = np.diff(got)
    limited = np.isclose(ramp, rate * T, rtol=0, atol=1e-12)
    assert limited[:100].all() if servo != "second_order" else limited[60:200].all()  # the 2nd order accelerates
    assert np.all(ramp <= rate * T + 1e-12)  # never faster than the limit
    assert plant.rate_limit_counts["pitch"] > 100 and plant.rate_limit_counts["yaw"] == 0


@pytest.mark.parametrize("servo", ["ideal", "first_order", "second_order"])
def test_a_transport_delay_shifts_the_response_by_exactly_that_many_periods(servo):
    commands = [(0.01 * math.sin(0.05 * k), 0.0, 0.0) for k in range(200)]
    base, late = servo_plant(servo=servo), servo_plant(servo=servo, delay_periods=3)
    a = np.array([base.step(c) and base.applied for c in commands])
    b = np.array([late.step(c) and late.applied for c in commands])
    assert np.array_equal(b[3:], a[:-3]) and np.all(b[:3] == 0.0)


def test_the_position_limit_clips_the_achieved_deflection_and_counts():
    plant = servo_plant(servo="first_order", swing_limit_rad=0.05)
    got = response(plant, (1.0, -1.0, 0.01), 300)
    assert got[:, 0].max() == 0.05 and got[:, 1].min() == -0.05 and got[-1, 2] == pytest.approx(0.01, abs=1e-6)
    assert plant.saturation_counts["pitch"] > 200 and plant.saturation_counts["roll"] == 0


def test_a_dead_band_ignores_small_command_errors():
    plant = servo_plant(dead_band_rad=0.01)
    assert response(plant, (0.005, -0.02, 0.0), 1)[0].tolist() == [0.0, -0.01, 0.0]


# -- sensors ---------------------------------------------------------------------------------------
def gyro_errors(config: SensorConfig, n: int, rate_hz: float = RATE_HZ, true=(0.0,) * 6) -> np.ndarray:
    s = Sensors(config, rate_hz, true)
    return np.array([s.measure(true)[3:] for _ in range(n)])


@pytest.mark.parametrize("rate_hz", [250.0, 1000.0])
def test_gyro_noise_has_the_variance_and_whiteness_of_its_density(rate_hz):
    density, n = 1e-3, 100_000
    e = gyro_errors(SensorConfig(enabled=True, seed=1, gyro_noise_density_rad_s_per_rthz=density), n, rate_hz)
    var = e.var(axis=0)
    expected = density**2 * rate_hz  # a density sampled at f has variance N^2 f
    assert np.all(np.abs(var / expected - 1) < 5 * math.sqrt(2 / n)), var / expected
    for axis in range(3):
        x = e[:, axis] - e[:, axis].mean()
        r1 = np.dot(x[1:], x[:-1]) / np.dot(x, x)
        assert abs(r1) < 5 / math.sqrt(n)


def test_the_bias_random_walk_grows_as_the_square_root_of_time():
    sigma_b, runs, n = 1e-3, 300, 1000
    walks = np.array([gyro_errors(SensorConfig(enabled=True, seed=s, gyro_bias_walk_rad_s_per_rts=sigma_b), n)[:, 2]
                      for s in range(runs)])
    for k in (99, 399, 999):  # the error at sample k carries k walk steps
        expected = sigma_b * math.sqrt(k * T)
        sd = walks[:, k].std()
        assert abs(sd / expected - 1) < 4 / math.sqrt(2 * runs), (k, sd / expected)


def test_quantisation_is_never_off_by_more_than_half_a_step():
    step = 1e-3
    s = Sensors(SensorConfig(enabled=True, rate_quantization_rad_s=step), RATE_HZ, (0.0,) * 6)
    rng = np.random.default_rng(5)
    for w in rng.uniform(-3, 3, (2000, 3)):
        m = s.measure((0.0, 0.0, 0.0, *w))[3:]
        assert np.all(np.abs(np.array(m) - w) <= step / 2 + 1e-15)
        assert np.allclose(np.round(np.array(m) / step) * step, m, rtol=0, atol=1e-15)


def test_same_seed_same_measurements_other_seed_other_ones():
    cfg = SensorConfig(enabled=True, seed=11, gyro_noise_density_rad_s_per_rthz=1e-4, gyro_bias_walk_rad_s_per_rts=1e-5,
                       attitude_noise_rad=1e-4)
    a, b = gyro_errors(cfg, 500), gyro_errors(cfg, 500)
    c = gyro_errors(replace(cfg, seed=12), 500)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_an_integrated_attitude_drifts_with_the_gyro_bias_and_a_delay_delays():
    bias = 2e-4
    s = Sensors(SensorConfig(enabled=True, gyro_bias_rad_s=bias, attitude="integrated"), RATE_HZ, (0.0,) * 6)
    theta = np.array([s.measure((0.0,) * 6)[2] for _ in range(1001)])
    drift = bias * np.arange(1001) * T
    # b t, to first order: the bias on the other axes tilts the kinematics by (b t)^2.
    assert np.all(np.abs(theta - drift) <= drift**2 + 1e-18) and theta[-1] > 0.99 * drift[-1]
    d = Sensors(SensorConfig(enabled=True, delay_periods=2), RATE_HZ, (0.0,) * 6)
    truths = [(0.0, 0.0, 0.01 * k, 0.0, 0.0, 0.0) for k in range(10)]
    assert [d.measure(x)[2] for x in truths] == [0.0, 0.0, *[0.01 * k for k in range(8)]]


# -- disturbances ----------------------------------------------------------------------------------
def open_loop(scenario_disturbance: DisturbanceConfig, n: int) -> np.ndarray:
    plant = Plant(VehicleModel(), RATE_HZ, disturbance=scenario_disturbance)
    return np.array([plant.state] + [plant.step((0.0, 0.0, 0.0)) for _ in range(n)])


def test_open_loop_step_disturbance_is_the_transfer_functions_step_response():
    amp = 0.5
    x = open_loop(DisturbanceConfig(pitch=AxisDisturbance(step_rad_s2=amp)), 3000)
    t = np.arange(3001) * T
    _, ref = ct.step_response(ct.tf([amp], [1, PAPER.pitch_damping_per_s, PAPER.pitch_stiffness_per_s2]), t)
    np.testing.assert_allclose(x[:, 2], ref, rtol=0, atol=1e-9)
    _, roll = ct.step_response(ct.tf([amp], [1, PAPER.roll_damping_per_s, 0]), t)
    x = open_loop(DisturbanceConfig(roll=AxisDisturbance(step_rad_s2=amp)), 3000)
    np.testing.assert_allclose(x[:, 0], roll, rtol=0, atol=1e-9)


def test_the_gust_profile_is_its_formula_sample_for_sample():
    a, t0, dur = 0.8, 0.5, 0.25
    d = Disturbance(DisturbanceConfig(yaw=AxisDisturbance(gust_amplitude_rad_s2=a, gust_start_s=t0,
                                                          gust_duration_s=dur)), RATE_HZ)
    t = np.arange(1000) * T
    got = np.array([body_accelerations(tk, d.numbers, d.turbulence)[1] for tk in t])
    inside = (t >= t0) & (t <= t0 + dur)
    expected = np.where(inside, a / 2 * (1 - np.cos(2 * np.pi * (t - t0) / dur)), 0.0)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


def test_turbulence_has_its_rms_and_its_first_order_correlation():
    rms, tc, n = 0.3, 0.05, 100_000
    d = Disturbance(DisturbanceConfig(seed=4, pitch=AxisDisturbance(turbulence_rms_rad_s2=rms,
                                                                     turbulence_time_constant_s=tc)), RATE_HZ)
    x = []
    for _ in range(n):
        x.append(body_accelerations(0.0, d.numbers, d.turbulence)[2])
        d.advance()
    x = np.array(x)
    a = math.exp(-T / tc)
    # correlated samples: the effective count is n (1 - a) / (1 + a)
    n_eff = n * (1 - a) / (1 + a)
    assert abs(x.std() / rms - 1) < 5 / math.sqrt(2 * n_eff)
    r1 = np.dot(x[1:] - x.mean(), x[:-1] - x.mean()) / np.dot(x - x.mean(), x - x.mean())
    assert abs(r1 - a) < 5 * math.sqrt((1 - a * a) / n)


# -- coefficients along the flight ----------------------------------------------------------------
def test_a_two_row_schedule_matches_solve_ivp_of_the_time_varying_system():
    times, a0s, bs = (30.0, 40.0), (30.0, 50.0), (40.0, 60.0)
    sched = CoefficientSchedule(times, {"pitch_stiffness_per_s2": a0s, "pitch_control_per_s2": bs}, 32.0)
    plant = Plant(VehicleModel(), RATE_HZ, schedule=sched)
    delta = 0.02
    x = np.array([plant.state] + [plant.step((delta, 0.0, 0.0)) for _ in range(3000)])

    def f(t, y):
        tf = 32.0 + t
        a0, b = np.interp(tf, times, a0s), np.interp(tf, times, bs)
        return [y[1], -a0 * y[0] - PAPER.pitch_damping_per_s * y[1] + b * delta]

    sol = solve_ivp(f, (0, 3.0), [0.0, 0.0], t_eval=np.arange(3001) * T, rtol=1e-12, atol=1e-14, method="DOP853")
    np.testing.assert_allclose(x[:, 2], sol.y[0], rtol=0, atol=1e-9)


@pytest.mark.parametrize(("table", "message"), [
    ("time_s = [38.0, 30.0]\npitch_control_per_s2 = [1.0, 2.0]", "strictly increasing"),
    ("time_s = [30.0, 38.0]\npitch_control_per_s2 = [1.0, -2.0]", r"pitch_control_per_s2: must be positive"),
    ("time_s = [30.0, 38.0]\npitch_stiffness_per_s2 = [1.0, nan]", r"pitch_stiffness_per_s2: must be finite"),
    ("time_s = [30.0, 38.0]\npitch_stiffness_per_s2 = [1.0]", r"pitch_stiffness_per_s2: expected a list of 2"),
    ("time_s = [30.0, 38.0]\nix_over_ic = [0.0, 0.1]", r"ix_over_ic: not a scheduled coefficient"),
    ("time_s = [30.0, 38.0]\nstart_time_s = 50.0", r"start_time_s: 50.0 is off the table"),
    ("time_s = []", r"time_s: expected a non-empty list"),
])
def test_a_bad_schedule_is_one_line_naming_file_and_key(tmp_path, table, message):
    path = tmp_path / "sched.toml"
    path.write_text(f"[vehicle.schedule]\n{table}\n")
    with pytest.raises(ScenarioError, match=r"sched\.toml: \[vehicle\.schedule\].*" + message):
        load_scenario(str(path))


@pytest.mark.parametrize(("text", "message"), [
    ("[actuator]\nservo = \"third_order\"", r"\[actuator\] servo: expected one of"),
    ("[actuator]\ndelay_periods = -1", r"\[actuator\] delay_periods: expected an integer >= 0"),
    ("[sensors]\nattitude = \"gps\"", r"\[sensors\] attitude: expected one of"),
    ("[sensors]\ngyro_noise_density_rad_s_per_rthz = -1.0", r"must not be negative"),
    ("[disturbance]\npitch_turbulence_time_constant_s = 0.0", r"must be positive"),
    ("[disturbance]\nthrust_step_rad_s2 = 1.0", r"\[disturbance\] thrust_step_rad_s2: unknown key"),
])
def test_bad_realism_keys_name_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    with pytest.raises(ScenarioError, match=message):
        load_scenario(str(path))


def test_realistic_flight_turns_everything_on_and_round_trips():
    s = load_scenario("realistic-flight")
    plant = s.plant()
    assert not plant.paper and s.sensors.enabled and s.disturbance.active and s.schedule is not None
    assert s.actuator.servo == "second_order" and s.actuator.rate_limit_rad_s and s.actuator.delay_periods
    assert scenario_from_dict(s.to_dict()) == s


# -- the plant server and the review --------------------------------------------------------------
def test_lockstep_over_memory_link_equals_the_offline_run_and_the_review_judges_the_true_attitude(tmp_path, capsys):
    scenario = replace(load_scenario("realistic-flight"), duration_s=1.0)
    plant_link, ap_link = MemoryLink.pair()
    out = tmp_path / "real.mcap"
    rec = Recorder(out, {"scenario": {"json": __import__("json").dumps(scenario.to_dict()), "name": scenario.name},
                         "run": {"role": "plant-server", "label.controller": "pd", "rate_hz": "1000.0",
                                 "duration_s": "1.0"}})
    plant_link.tap = rec.tap
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep"), rec)
    summary = server.run()
    t.join(30)
    rec.close()
    assert summary["outcome"] == "completed" and summary["warnings"] == []
    offline = simulate(scenario, AutopilotConfig("pd"))
    run = read_recording(out)
    true = run.true_states
    order = np.argsort(true["seq"])
    np.testing.assert_array_equal(true["theta_rad"][order], offline.state[:, 2])  # JSON carries floats exactly
    sent = run.states["theta_rad"][np.argsort(run.states["seq"])]
    assert np.array_equal(sent, offline.measured[:, 2]) and not np.array_equal(sent, offline.state[:, 2])
    capsys.readouterr()
    status = hil_main(["review", str(out), "--json"])
    doc = __import__("json").loads(capsys.readouterr().out)
    assert status == 0 and doc["metrics_on"].startswith("true attitude")
    assert doc["results"]["pd"]["pitch"]["sse"] == pytest.approx(offline.metrics()["pitch"]["sse"], abs=1e-12)
    limits = doc["loop"]["time_in_limits_s"]
    expected = offline.limit_time_s()
    for ch in ("pitch", "yaw", "roll"):  # the offline run also times its last, unapplied sample: none
        assert limits[ch]["position_limit_s"] == pytest.approx(expected[ch]["position_limit_s"], abs=1e-9)
        assert limits[ch]["rate_limit_s"] == pytest.approx(expected[ch]["rate_limit_s"], abs=1e-9)


def test_hil_simulate_out_records_true_and_measured_apart(tmp_path, capsys):
    scenario = replace(load_scenario("realistic-flight"), duration_s=0.5)
    tr = simulate(scenario, AutopilotConfig("pd"))
    path = record_offline(tr, scenario, "pd", tmp_path / "off.mcap")
    run = read_recording(path)
    assert np.array_equal(run.true_states["theta_rad"], tr.state[:, 2])
    assert np.array_equal(run.states["theta_rad"], tr.measured[:, 2])
    assert run.judged_states[0] is run.true_states
