"""When a command takes effect: piecewise periods, the modelled delay, and its agreement
across the lockstep plant, the offline loop and an independent integration."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from hil.offline.simulate import simulate
from plant_server.command_timing import ActuationQueue, CommandDelay
from plant_server.scenario import ScenarioError, load_scenario, scenario_from_dict
from plant_server.server import PlantServer, ServerConfig
from protocols.memory import MemoryLink

pytestmark = pytest.mark.timeout(180)


def _delayed(name: str, delay_s: float, jitter_s: float = 0.0, seed: int = 0, duration_s: float | None = None):
    s = load_scenario(name)
    return replace(s, command_delay=CommandDelay(delay_s, jitter_s, seed), duration_s=duration_s or s.duration_s)


# -- the plant core -------------------------------------------------------------------------------
def test_an_actuation_at_offset_zero_is_the_whole_period_bit_for_bit():
    for name in ("paper-coupled", "realistic-flight"):
        a, b = load_scenario(name).plant(), load_scenario(name).plant()
        for k in range(200):
            u = (0.3 * math.sin(k / 7), -0.2, 0.1 * math.cos(k / 5))
            a.step(u)
            b.step_timed([(0.0, u)])
            assert a.state == b.state and a.applied == b.applied


def test_a_piecewise_period_matches_an_independent_integration():
    """Pitch channel of the paper plant, a command arriving 0.37 ms into each 1 ms period,
    against scipy's adaptive integrator over the same piecewise-constant input."""
    s = load_scenario("paper-nominal")
    p = s.vehicle
    plant = s.plant()
    period, offset = plant.period_s, 0.37e-3
    rng = np.random.default_rng(3)
    commands = rng.uniform(-1, 1, 40)
    x = np.zeros(2)
    held = 0.0
    for u in commands:
        plant.step_timed([(offset, (float(u), 0.0, 0.0))])
        for lo, hi, c in ((0.0, offset, held), (offset, period, u)):
            sol = solve_ivp(lambda _t, y, c=c: [y[1], -p.pitch_stiffness_per_s2 * y[0] - p.pitch_damping_per_s * y[1]
                                                + p.pitch_control_per_s2 * c],
                            (lo, hi), x, rtol=1e-12, atol=1e-14)
            x = sol.y[:, -1]
        held = u
        assert plant.state[2] == pytest.approx(x[0], abs=1e-9)
        assert plant.state[5] == pytest.approx(x[1], abs=1e-7)


def test_no_actuation_holds_the_command_in_effect():
    a, b = load_scenario("realistic-flight").plant(), load_scenario("realistic-flight").plant()
    u = (0.2, 0.0, 0.0)
    a.step(u)
    b.step(u)
    a.step(u)
    b.step_timed([])
    assert a.state == b.state


def test_the_servo_rate_limit_acts_per_piece():
    s = load_scenario("paper-nominal")
    s = replace(s, actuator=replace(s.actuator, rate_limit_rad_s=100.0))
    plant = s.plant()
    plant.step_timed([(0.6e-3, (1.0, 0.0, 0.0))])  # 0.4 ms left: at most 0.04 rad
    assert plant.applied[0] == pytest.approx(0.04)


def test_the_queue_discards_a_command_that_would_act_after_a_newer_one():
    q = ActuationQueue()
    assert q.add(0.0035, 1, "one") == 0
    assert q.add(0.0031, 2, "two") == 1  # acts before "one" would: "one" is late
    assert q.add(0.0040, 3, "three") == 0
    due = q.take(0.003, 0.004)
    assert [(round(a.offset_s, 9), a.state_seq) for a in due] == [(0.0001, 2)]
    assert [a.state_seq for a in q.take(0.004, 0.005)] == [3]


# -- the modelled delay ---------------------------------------------------------------------------
@pytest.mark.parametrize("delay_s", [0.0, 0.4e-3, 2.5e-3])
def test_the_offline_pitch_overshoot_under_a_delay_matches_an_exact_delayed_loop(delay_s):
    """The PD on the paper's pitch plant with every command acting delay_s after its sample,
    integrated independently (scipy between the instants where the input changes)."""
    s = load_scenario("paper-nominal")
    p, g = s.vehicle, AutopilotConfig("pd").pd_gains
    period = 1.0 / s.rate_hz
    n = s.steps + 1
    x = np.zeros(2)
    prev_e = 0.0
    u_now = 0.0
    pending: list[tuple[float, float]] = []
    theta = []
    for k in range(n):
        theta.append(x[0])
        e = 1.0 - x[0]
        de = (e - prev_e) / period
        prev_e = e
        pending.append((k * period + delay_s, g.kp * e + g.kd_s * de))
        t0, t1 = k * period, (k + 1) * period
        t = t0
        while True:
            nxt = pending[0][0] if pending else math.inf
            end = min(t1, nxt)
            if end > t:
                sol = solve_ivp(lambda _t, y, c=u_now: [y[1], -p.pitch_stiffness_per_s2 * y[0]
                                                        - p.pitch_damping_per_s * y[1] + p.pitch_control_per_s2 * c],
                                (t, end), x, rtol=1e-11, atol=1e-13)
                x = sol.y[:, -1]
                t = end
            if pending and pending[0][0] < t1 and pending[0][0] <= t:
                u_now = pending.pop(0)[1]
                continue
            break
    ours = simulate(_delayed("paper-nominal", delay_s), AutopilotConfig("pd"))
    np.testing.assert_allclose(ours.angle("pitch"), theta, atol=1e-7)


def test_with_the_default_zero_delay_nothing_changes():
    s = load_scenario("realistic-flight")
    assert not s.command_delay.active
    a = simulate(s, AutopilotConfig("fuzzy"))
    b = simulate(replace(s, command_delay=CommandDelay(0.0, 0.0, 5)), AutopilotConfig("fuzzy"))
    np.testing.assert_array_equal(a.state, b.state)


def test_a_jittered_delay_discards_commands_overtaken_and_is_seeded():
    a = simulate(_delayed("paper-nominal", 2e-3, 1.5e-3, seed=4), AutopilotConfig("pd"))
    b = simulate(_delayed("paper-nominal", 2e-3, 1.5e-3, seed=4), AutopilotConfig("pd"))
    c = simulate(_delayed("paper-nominal", 2e-3, 1.5e-3, seed=5), AutopilotConfig("pd"))
    np.testing.assert_array_equal(a.state, b.state)
    assert not np.array_equal(a.state, c.state)
    acted = [seq for period in a.actuations for _, seq in period]
    assert acted == sorted(acted)  # never an older command after a newer one
    assert len(acted) < len(a.actuations)  # some were overtaken (a 1 kHz loop with +-1.5 ms of jitter)


def _run_lockstep(scenario, controller="pd"):
    plant_link, ap_link = MemoryLink.pair()
    states = []
    plant_link.tap = lambda rec: states.extend(m for m in rec.decoded if type(m).__name__ == "VehicleState"
                                               and rec.direction == "tx")
    node = AutopilotNode(ap_link, AutopilotConfig(controller), NodeConfig(max_runtime_s=60))
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep"))
    summary = server.run()
    t.join(30)
    assert summary["outcome"] == "completed"
    return np.array([[s.phi_rad, s.psi_rad, s.theta_rad, s.w_x_rad_s, s.w_y_rad_s, s.w_z_rad_s] for s in states]), \
        summary


@pytest.mark.parametrize(("delay_s", "jitter_s"), [(0.0, 0.0), (0.4e-3, 0.0), (2.5e-3, 0.0), (2.5e-3, 1e-3)])
def test_lockstep_with_a_modelled_delay_is_the_offline_loop_bit_for_bit(delay_s, jitter_s):
    scenario = _delayed("paper-coupled", delay_s, jitter_s, seed=2, duration_s=0.6)
    sent, summary = _run_lockstep(scenario)
    offline = simulate(scenario, AutopilotConfig("pd"))
    np.testing.assert_array_equal(sent, offline.state)
    if jitter_s:
        assert summary["late_commands"] > 0


@pytest.mark.parametrize("name", ["paper-coupled", "realistic-flight"])
def test_an_offline_recording_with_a_modelled_delay_says_what_the_plant_records(tmp_path, name):
    """A lockstep run's step records (the plant's own) against the offline run's recording, with
    commands overtaken and periods without an arrival: the command in effect, what acted when, and
    which channels were saturated. (The offline record once said state k's command was in effect in
    every period none arrived, and judged saturation by it.)"""
    import json

    from hil.offline.simulate import record_offline
    from logs.recorder import Recorder
    from logs.recording import read_recording

    scenario = _delayed(name, 2.5e-3, 1.5e-3, seed=2, duration_s=0.6)
    plant_link, ap_link = MemoryLink.pair()
    live = tmp_path / "lockstep.mcap"
    rec = Recorder(live, {"scenario": {"json": json.dumps(scenario.to_dict()), "name": scenario.name},
                          "run": {"role": "plant-server", "label.controller": "pd"}})
    plant_link.tap = rec.tap
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    summary = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep"), rec).run()
    t.join(30)
    rec.close()
    assert summary["outcome"] == "completed"
    offline = read_recording(record_offline(simulate(scenario, AutopilotConfig("pd")), scenario, "pd",
                                            tmp_path / "offline.mcap"))
    plant = read_recording(live)
    for col in ("seq", "command_seq", "saturated", "saturated_pitch", "saturated_yaw", "saturated_roll"):
        np.testing.assert_array_equal(offline.steps[col], plant.steps[col], err_msg=col)
    for col in ("step_seq", "offset_ns", "command_seq", "delay_ns"):
        np.testing.assert_array_equal(offline.actuations[col], plant.actuations[col], err_msg=col)
    held = len(plant.steps["seq"]) - len(np.unique(plant.actuations["step_seq"]))
    assert held > 0  # periods in which no command arrived: the case the record got wrong
    if name == "realistic-flight":
        assert plant.steps["saturated"].any()


# -- bad input ------------------------------------------------------------------------------------
@pytest.mark.parametrize(("run", "key"), [
    ({"command_delay_s": -0.001}, "command_delay_s"),
    ({"command_delay_s": float("inf")}, "command_delay_s"),
    ({"command_delay_s": 10.0}, "command_delay_s"),
    ({"command_delay_s": 0.001, "command_delay_jitter_s": 0.002}, "command_delay_jitter_s"),
    ({"command_delay_jitter_s": -1.0}, "command_delay_jitter_s"),
    ({"command_delay_seed": 1.5}, "command_delay_seed"),
])
def test_a_bad_delay_is_one_line_naming_the_key(run, key):
    with pytest.raises(ScenarioError, match=rf"\[run\] {key}:"):
        scenario_from_dict({"run": run})


def test_a_bad_delay_on_the_command_line_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\ncommand_delay_s = -0.5\n")
    p = subprocess.run([sys.executable, "-m", "hil.cli", "simulate", "--scenario", str(bad)], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "command_delay_s" in lines[0]


# -- the batch engine -------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "controller"), [("paper-coupled", "pd"), ("realistic-flight", "fuzzy"),
                                                  ("realistic-flight", "pd"), ("realistic-gimbal", "pd")])
def test_batch_lanes_with_modelled_delays_equal_the_scalar_loop(name, controller):
    from hil.offline.batch import simulate_batch

    delays = [(0.0, 0.0), (0.4e-3, 0.0), (2.5e-3, 0.0), (2.5e-3, 1e-3), (1.3e-3, 1.3e-3), (0.7e-3, 0.2e-3)]
    scenarios = [_delayed(name, d, j, seed=i, duration_s=0.8) for i, (d, j) in enumerate(delays)]
    configs = [AutopilotConfig(controller)] * len(scenarios)
    run = simulate_batch(scenarios, configs, keep_trajectories=True)
    for lane, s in enumerate(scenarios):
        scalar = simulate(s, configs[lane])
        assert not run.metrics[lane]["failed"]
        np.testing.assert_allclose(run.angles[:, lane, :], scalar.state[:, :3], rtol=0, atol=1e-9)


def test_a_can_recording_replays_within_its_transport_tolerance(tmp_path):
    """The replay of a lockstep run over python-can's virtual bus (the DBC's quantisation in
    the loop), against the tolerance hil review --replay-delays applies to CAN."""
    import json
    import uuid

    from hil.offline.replay import replay, replay_tolerance_rad
    from logs.recorder import Recorder
    from logs.recording import read_recording
    from protocols.can_link import CanLink
    from protocols.messages import Node

    s = replace(load_scenario("paper-nominal"), duration_s=1.0)
    out = tmp_path / "can.mcap"
    recorder = Recorder(out, {"scenario": {"json": json.dumps(s.to_dict())},
                              "run": {"label.controller": "pd", "transport": "can", "failsafe": "hold"}})
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    with CanLink(Node.PLANT, interface="virtual", channel=channel, tap=recorder.tap) as plant_link, \
            CanLink(Node.AUTOPILOT, interface="virtual", channel=channel) as ap_link:
        node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
        t = threading.Thread(target=node.run, daemon=True)
        t.start()
        assert PlantServer(s, plant_link, ServerConfig(mode="lockstep"), recorder).run()["outcome"] == "completed"
        t.join(30)
    recorder.close()
    r = replay(read_recording(out))
    assert 0.0 < r.max_angle_error_rad <= replay_tolerance_rad("can")


def test_the_arbiter_counts_every_command_that_never_acts_by_why():
    """Realtime: two commands received at one instant act as the newer (the other overtaken); one
    answering a state already latched is older; what arrives in a period flown in failsafe is
    dropped. Lockstep: an answer after its period was flown without it. The total is their sum."""
    from typing import NamedTuple

    from plant_server.arbiter import CommandArbiter

    class Cmd(NamedTuple):
        state_seq: int

    a = CommandArbiter("realtime", "arrival", CommandDelay(), 1e-3)
    assert a.receive(Cmd(0), 100, True) and a.receive(Cmd(1), 100, True)
    assert not a.receive(Cmd(1), 200, True)
    assert [c.state_seq for _, c in a.realtime(0, 1000)] == [1]
    assert a.receive(Cmd(2), 1500, True) and a.receive(Cmd(3), 1700, True)
    assert a.realtime(1000, 2000, fresh=False) == []
    assert (a.late.overtaken, a.late.answers_an_older_state, a.late.dropped_by_failsafe) == (1, 1, 2)
    b = CommandArbiter("lockstep", "arrival", CommandDelay(), 1e-3)
    b.flown_without(7, Cmd(5))
    b.flown_without(7, Cmd(-1))  # a countdown's answer: it was never to act in flight
    assert b.late.after_its_period == 1 and a.late.total == 4 and b.late.total == 1
