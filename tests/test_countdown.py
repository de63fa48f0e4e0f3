"""The countdown before T-0: the vehicle held, the loop closed, the step's reference from one
exact state onward, and nothing of it in the step metrics."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.guidance import GuidanceSchedule
from hil.offline.simulate import simulate
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.loop_metrics import run_results
from logs.recording import read_recording
from plant_server.scenario import ScenarioError, countdown_periods, load_scenario, scenario_from_dict
from protocols.can_codec import CanCodec
from protocols.mavlink_codec import MavlinkCodec
from protocols.messages import Guidance, Node

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(180)


def test_countdown_periods_end_on_a_whole_millisecond():
    assert countdown_periods(None, "realtime", 1000.0) == 1000  # the realtime default: 1 s
    assert countdown_periods(None, "lockstep", 1000.0) == 0
    assert countdown_periods(None, "offline", 1000.0) == 0
    assert countdown_periods(0.0105, "lockstep", 1000.0) == 11  # at least the time asked for
    assert countdown_periods(1.0, "lockstep", 300.0) == 300
    # 400 Hz: 3 periods are 7.5 ms, so T-0 moves to 4 (10 ms), where MAVLink's ms can say it.
    assert countdown_periods(0.0051, "lockstep", 400.0) == 4
    for rate, asked in ((250.0, 0.3), (400.0, 0.999), (333.0, 0.2)):
        n = countdown_periods(asked, "lockstep", rate)
        assert n >= asked * rate - 1e-9
        assert round(n * 1e6 / rate) % 1000 == 0


@pytest.mark.parametrize("value", [-1.0, math.inf, math.nan, 601.0, "1 s", True])
def test_a_bad_countdown_is_refused_naming_the_key(value):
    with pytest.raises(ScenarioError, match=r"\[run\] countdown_s"):
        scenario_from_dict({"run": {"countdown_s": value}}, "x.toml")


def test_a_bad_countdown_on_the_command_line_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[run]\ncountdown_s = -0.5\n', encoding="utf-8")
    for argv in (["rehearse", "--scenario", str(bad), "--mode", "lockstep"],
                 ["rehearse", "--countdown-s", "1e4", "--mode", "lockstep"],
                 ["simulate", "--scenario", str(bad)]):
        p = subprocess.run([sys.executable, "-m", "hil.cli", *argv, "--out" if argv[0] == "rehearse" else "--json",
                            *([str(tmp_path / "x.mcap")] if argv[0] == "rehearse" else [])],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "countdown" in lines[0], p.stderr
        assert not (tmp_path / "x.mcap").exists()


def test_guidance_applies_from_its_time_and_not_before():
    g = GuidanceSchedule()
    assert g.reference_at(0) is None
    g.add(Guidance(0.0, 0.0, 0.0))  # the countdown's: at once
    g.add(Guidance(1.0, 0.0, 0.0, 500_000))  # the flight's, ahead of T-0
    g.add(Guidance(0.0, 0.0, 0.0))  # the countdown's again, repeated after it: the flight's still waits
    assert g.reference_at(0) == (0.0, 0.0, 0.0)
    assert g.reference_at(499_999) == (0.0, 0.0, 0.0)
    assert g.reference_at(500_000) == (1.0, 0.0, 0.0)
    g.add(Guidance(0.0, 0.0, 0.0))  # a late repeat of the countdown's cannot take the step back
    assert g.reference_at(500_001) == (1.0, 0.0, 0.0)


def test_the_guidance_start_time_travels_on_mavlink_and_is_refused_where_it_cannot():
    plant, autopilot = MavlinkCodec(Node.PLANT), MavlinkCodec(Node.AUTOPILOT)
    (unit,) = plant.encode(Guidance(0.75, 0.0, 0.0, 1_000_000))
    (got,) = [m for m in autopilot.decode_datagram(unit) if isinstance(m, Guidance)]
    assert got.from_time_us == 1_000_000
    assert got.pitch_rad == pytest.approx(0.75, abs=1e-6)
    with pytest.raises(ValueError, match="whole millisecond"):
        plant.encode(Guidance(0.75, 0.0, 0.0, 1_000_500))
    with pytest.raises(ValueError, match="carries no time"):
        CanCodec(Node.PLANT).encode(Guidance(0.75, 0.0, 0.0, 1_000_000))


def test_offline_with_a_countdown_equals_offline_without_bit_for_bit():
    base = replace(load_scenario("paper-coupled"), duration_s=1.0)
    for controller in ("pd", "fuzzy"):
        a = simulate(base, AutopilotConfig(controller))
        b = simulate(base.with_countdown(0.25), AutopilotConfig(controller))
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.commanded, b.commanded)


def _commands_by_seq(cols):
    order = np.argsort(cols["state_seq"], kind="stable")
    return cols["state_seq"][order], cols["delta_theta_rad"][order]


def test_lockstep_with_a_countdown_equals_lockstep_without_from_t0(tmp_path, free_udp_port):
    """paper-nominal over MAVLink: the states from T-0 bit for bit; the countdown's answers are
    all zero (the controller at rest on the initial attitude) and the T-0 state's is the kick,
    so the step took effect at that state exactly; none of the countdown is in the metrics."""
    runs = {}
    for countdown_s in (0.0, 0.3):
        out = tmp_path / f"cd{countdown_s}.mcap"
        res = run_rehearsal(Rehearsal("paper-nominal", "mavlink", "lockstep", "pd", str(out), free_udp_port,
                                      duration_s=0.5, countdown_s=countdown_s, quiet=True))
        assert res["exit_status"] == {"plant": 0, "autopilot": 0}
        runs[countdown_s] = read_recording(out)
    plain, counted = runs[0.0], runs[0.3]
    assert plain.countdown is None
    for f in ("seq", "sim_time_us", "phi_rad", "psi_rad", "theta_rad", "w_x_rad_s", "w_y_rad_s", "w_z_rad_s"):
        np.testing.assert_array_equal(np.sort(counted.states[f]) if f == "seq" else counted.states[f],
                                      np.sort(plain.states[f]) if f == "seq" else plain.states[f])
    np.testing.assert_array_equal(counted.steps["delta_theta_rad"], plain.steps["delta_theta_rad"])
    assert counted.states["seq"].min() == 0 and len(counted.steps["seq"]) == 500
    assert np.all(counted.actuations["command_seq"] >= 0)  # no countdown answer ever acted
    cd = counted.countdown
    assert cd is not None and cd.periods == 300
    assert sorted(cd.states["seq"].tolist()) == list(range(-300, 0))
    seqs, dtheta = _commands_by_seq(cd.commands)
    assert seqs.tolist() == list(range(-300, 0))
    assert np.all(dtheta == 0.0)
    flight_seqs, flight_dtheta = _commands_by_seq(counted.commands)
    assert flight_seqs[0] == 0 and flight_dtheta[0] > 300.0  # the PD's derivative kick, at T-0's state
    assert counted.guidance == plain.guidance == (1.0, 0.0, 0.0)
    loop = run_results(counted)["loop"]
    assert loop["states_sent"] == 501 and loop["countdown"]["states_answered"] == 300
    assert loop["countdown"]["latency"]["samples"] == 300


def test_a_realtime_countdown_stays_out_of_the_flight(tmp_path, free_udp_port):
    """Whatever the machine's load: the countdown's states are all sent and recorded apart,
    the flight counts from T-0, and no answer to a countdown state acts."""
    out = tmp_path / "rt.mcap"
    res = run_rehearsal(Rehearsal("paper-nominal", "mavlink", "realtime", "pd", str(out), free_udp_port,
                                  duration_s=0.3, countdown_s=0.2, quiet=True))
    assert res["exit_status"]["plant"] in (0, 4)  # 4: degraded under load, still a run
    run = read_recording(out)
    assert run.countdown is not None and sorted(run.countdown.states["seq"].tolist()) == list(range(-200, 0))
    assert run.states["seq"].min() == 0 and len(run.steps["seq"]) == 300
    assert run.steps["seq"].min() == 0
    assert np.all((run.actuations["command_seq"] >= 0) | (run.actuations["command_seq"] == -1))
    summary = res["plant"]["countdown"]
    assert summary["periods"] == 200 and summary["answered"] <= 200
    assert res["plant"]["steps"] == 300


def _fly_in_process(scenario, plant_link, ap_link):
    """Plant and autopilot on two threads over the given pair; the states the plant sent."""
    import threading

    from autopilot.node import AutopilotNode, NodeConfig
    from plant_server.server import PlantServer, ServerConfig

    sent = []
    plant_link.tap = lambda rec: sent.extend(m for m in rec.decoded if rec.direction == "tx"
                                             and type(m).__name__ == "VehicleState")
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    summary = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep")).run()
    t.join(30)
    assert summary["outcome"] == "completed" and not t.is_alive()
    return summary, sent


@pytest.mark.parametrize("transport", ["memory", "can"])
def test_the_step_applies_from_t0_on_a_link_without_a_guidance_time_too(transport):
    """CAN's guidance frame has no room for a start time: the plant sends the step just before
    the T-0 state. Over python-can's virtual bus (and the exact memory link, which carries the
    time) the states from T-0 equal a run without a countdown."""
    import uuid

    from protocols.can_link import CanLink
    from protocols.memory import MemoryLink

    def pair():
        if transport == "memory":
            return MemoryLink.pair()
        channel = f"cd-{uuid.uuid4().hex[:8]}"
        return (CanLink(Node.PLANT, interface="virtual", channel=channel),
                CanLink(Node.AUTOPILOT, interface="virtual", channel=channel))

    base = replace(load_scenario("paper-nominal"), duration_s=0.3)
    flights = {}
    for countdown_s in (0.0, 0.05):
        plant_link, ap_link = pair()
        with plant_link, ap_link:
            summary, sent = _fly_in_process(base.with_countdown(countdown_s), plant_link, ap_link)
        n = summary["countdown"]["periods"] if summary["countdown"] else 0
        assert [s.seq for s in sent] == list(range(n + 301))  # the wire counts from the first state
        flights[countdown_s] = [(s.seq - n, s.phi_rad, s.psi_rad, s.theta_rad, s.w_z_rad_s) for s in sent[n:]]
        assert all(s.theta_rad == 0.0 for s in sent[:n + 1])  # held through the countdown, up to T-0
    assert flights[0.05] == flights[0.0]


def test_the_countdown_is_never_judged_as_flight_windows():
    """The status windows (and their 'flown behind its clock' flag) count from T-0: with a status
    every 0.1 s, a 1 s countdown adds none to the flight's (at most one a status period of the
    flight's wall time, plus the one T-0 starts), however slowly a loaded machine flies it."""
    import threading

    from autopilot.node import AutopilotNode, NodeConfig
    from plant_server.server import PlantServer, ServerConfig
    from protocols.memory import MemoryLink

    plant_link, ap_link = MemoryLink.pair()
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=30))
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    scenario = replace(load_scenario("paper-nominal"), duration_s=0.3).with_countdown(1.0)
    summary = PlantServer(scenario, plant_link, ServerConfig(mode="realtime", status_period_s=0.1)).run()
    t.join(30)
    assert summary["countdown"]["periods"] == 1000 and summary["steps"] == 300
    assert summary["status_windows"] <= summary["wall_time_s"] / 0.1 + 1
