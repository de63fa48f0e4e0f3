"""Plant server and autopilot node loops in one process (threads), over the in-memory link
and over python-can's in-process virtual bus."""

from __future__ import annotations

import threading
import uuid
from dataclasses import replace

import numpy as np
import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from hil.offline.simulate import simulate
from logs.recorder import Recorder
from logs.recording import read_recording
from plant_server.scenario import load_scenario
from plant_server.server import NoAutopilot, PlantServer, ServerConfig
from protocols.can_link import CanLink
from protocols.memory import MemoryLink
from protocols.messages import Health, Heartbeat, Mode, Node

pytestmark = pytest.mark.timeout(120)


def run_pair(scenario, plant_link, ap_link, controller="pd", mode="lockstep", recorder=None, **server_kw):
    node = AutopilotNode(ap_link, AutopilotConfig(controller), NodeConfig(max_runtime_s=60))
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("ap", node.run()), daemon=True)
    t.start()
    server = PlantServer(scenario, plant_link, ServerConfig(mode=mode, **server_kw), recorder)
    result["plant"] = server.run()
    t.join(30)
    assert not t.is_alive()
    return server, result


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_lockstep_over_memory_link_is_exactly_the_offline_simulation(controller):
    scenario = replace(load_scenario("paper-coupled"), duration_s=1.0)
    plant_link, ap_link = MemoryLink.pair()
    states = []
    plant_link.tap = lambda rec: states.extend(m for m in rec.decoded if type(m).__name__ == "VehicleState"
                                               and rec.direction == "tx")
    _, res = run_pair(scenario, plant_link, ap_link, controller)
    assert res["plant"]["outcome"] == "completed" and res["ap"]["answered"] == 1001
    offline = simulate(scenario, AutopilotConfig(controller))
    sent = np.array([[s.phi_rad, s.psi_rad, s.theta_rad, s.w_x_rad_s, s.w_y_rad_s, s.w_z_rad_s] for s in states])
    np.testing.assert_array_equal(sent, offline.state)  # JSON carries floats exactly: same loop, same numbers


# DBC quantisation: feedback angles to 2^-18 rad (x kd/dt = 351: 1.3e-3 rad of deflection noise)
# and deflections to 2^-11 rad; through the loop that keeps pitch within a few 1e-3 rad.
CAN_PITCH_TOLERANCE_RAD = 5e-3


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_lockstep_over_python_can_virtual_bus_within_dbc_quantisation(tmp_path, controller):
    scenario = load_scenario("paper-nominal")
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    out = tmp_path / "can.mcap"
    recorder = Recorder(out, {"run": {"label.controller": controller}})
    with CanLink(Node.PLANT, interface="virtual", channel=channel, tap=recorder.tap) as plant_link, \
            CanLink(Node.AUTOPILOT, interface="virtual", channel=channel) as ap_link:
        _, res = run_pair(scenario, plant_link, ap_link, controller, recorder=recorder)
    recorder.close()
    assert res["plant"]["outcome"] == "completed"
    assert res["plant"]["link"]["rejected"] == {}
    run = read_recording(out)
    theta = run.states["theta_rad"][np.argsort(run.states["seq"])]
    offline = simulate(scenario, AutopilotConfig(controller)).angle("pitch")
    err = np.max(np.abs(theta - offline))
    assert 0.0 < err < CAN_PITCH_TOLERANCE_RAD
    assert run.topics["/raw/tx"] == res["plant"]["link"]["tx_units"]


def test_plant_without_autopilot_says_so():
    plant_link, _ = MemoryLink.pair()
    server = PlantServer(load_scenario("paper-nominal"), plant_link, ServerConfig(mode="lockstep",
                                                                                  wait_for_autopilot_s=0.3))
    with pytest.raises(NoAutopilot, match=r"no autopilot heartbeat within 0\.3 s"):
        server.run()


def test_lockstep_command_timeout_engages_failsafe_and_steps_on():
    scenario = replace(load_scenario("paper-nominal"), duration_s=0.05)
    plant_link, ap_link = MemoryLink.pair()
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))  # alive, but never answers
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep", command_timeout_s=0.05,
                                                            failsafe="neutral"))
    summary = server.run()
    assert summary["outcome"] == "completed" and summary["steps"] == 50
    assert summary["command_timeouts"] == 1 and summary["failsafe_engaged"] == 1
    assert summary["failsafe_steps"] == 50
    assert server.plant.state == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # neutral swing from rest: nothing moved


@pytest.mark.parametrize("command_timing", ["arrival", "deadline"])
def test_realtime_watchdog_counts_from_the_start_until_the_first_command(command_timing):
    # Alive but silent. Arrival: the first stale_after_periods periods are the autopilot starting
    # (the actuators at rest, no failsafe); the next one is stale, and the failsafe holds from
    # there. Deadline: period 0 waits for its answer as lockstep does (the clock starts once the
    # loop is closed), times out and engages the failsafe at once; every period after is counted
    # in it, commanded or not.
    scenario = replace(load_scenario("paper-nominal"), duration_s=0.05, countdown_s=0.0)  # 50 periods at 1 kHz
    plant_link, ap_link = MemoryLink.pair()
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))
    server = PlantServer(scenario, plant_link, ServerConfig(mode="realtime", stale_after_periods=5,
                                                            failsafe="neutral", command_timing=command_timing,
                                                            command_timeout_s=0.05))
    summary = server.run()
    assert summary["steps"] == 50 and summary["failsafe_engaged"] == 1
    if command_timing == "arrival":
        assert summary["watchdog_stale"] == 1 and summary["command_timeouts"] == 0
        assert summary["failsafe_steps"] == 50 - 5
    else:
        assert summary["command_timeouts"] == 1 and summary["watchdog_stale"] == 0
        assert summary["failsafe_steps"] == 50
    assert server.plant.state == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_bus_logger_sees_every_frame_both_nodes_sent(tmp_path):
    from hil.rig.bus_logger import record_bus

    channel = f"hil-{uuid.uuid4().hex[:8]}"
    done = threading.Event()
    listening = threading.Event()
    out = tmp_path / "bus.mcap"
    logger: dict = {}
    t = threading.Thread(target=lambda: logger.update(record_bus(
        "virtual", channel, str(out), should_stop=lambda: "done" if done.is_set() else None,
        ready=listening.set)), daemon=True)
    t.start()
    assert listening.wait(10)
    scenario = replace(load_scenario("paper-coupled"), duration_s=0.5)
    with CanLink(Node.PLANT, interface="virtual", channel=channel) as plant_link, \
            CanLink(Node.AUTOPILOT, interface="virtual", channel=channel) as ap_link:
        _, res = run_pair(scenario, plant_link, ap_link, "fuzzy")
        done.set()  # the logger drains the bus before it stops
        t.join(30)
    sent = res["plant"]["link"]["tx_units"] + res["ap"]["link"]["tx_units"]
    assert logger["frames"] == sent and logger["rejected"] == {}
    run = read_recording(out)
    assert run.complete and run.topics["/raw/rx"] == sent
    assert len(run.states["seq"]) == 501 and len(run.commands["state_seq"]) == 501  # decoded, echoes resolved


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_can_commands_at_full_scale_are_never_rejected(controller):
    """realistic-gimbal saturates (0.1745 rad): a full deflection rounded to the DBC's 2^-10 rad
    step would be 0.1748 rad, beyond the limit; quantised toward zero it is accepted, and the
    saturation is counted, not the commands rejected."""
    scenario = replace(load_scenario("realistic-gimbal"), duration_s=0.5)
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    with CanLink(Node.PLANT, interface="virtual", channel=channel) as plant_link, \
            CanLink(Node.AUTOPILOT, interface="virtual", channel=channel) as ap_link:
        _, res = run_pair(scenario, plant_link, ap_link, controller)
    plant = res["plant"]
    assert plant["outcome"] == "completed" and plant["warnings"] == []
    assert plant["link"]["rejected"] == {} and plant["failsafe_steps"] == 0
    assert res["ap"]["clipped"] > 0  # the autopilot did ask for more than full scale
    assert plant["clipped_commands"] == res["ap"]["clipped"]  # and the plant counted each one it applied


def test_can_quantisation_never_exceeds_the_announced_full_scale():
    from protocols.can_codec import CanCodec

    codec = CanCodec(Node.AUTOPILOT)
    step = 2.0**-10
    for fs in (0.1745, 0.2, 0.3 + step / 2, 1.0, 400.0):
        codec.swing_full_scale_rad = fs
        for v in np.linspace(-fs, fs, 2001):
            q = codec.quantise_deflection(float(v))
            assert abs(q) <= fs and abs(q - v) < step  # within one step, never beyond full scale
            assert abs(round(q / step) * step - q) < 1e-15  # on the wire's grid
        assert codec.quantise_deflection(0.1) == round(0.1 / step) * step  # inside: nearest step, as before


def test_a_loop_that_never_closes_says_so_and_the_cli_exits_non_zero():
    """The issue's CAN run: every command rejected, every step in failsafe, exit 0 and no warning.
    Reproduced on the memory link with an autopilot that answers out of range."""
    scenario = replace(load_scenario("realistic-gimbal"), duration_s=0.2)
    plant_link, ap_link = MemoryLink.pair()
    ap_link.max_abs_deflection_rad = None
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=30))
    node.full_scale_rad = 10.0  # believes in a larger full scale than the plant announces
    original = node._answer

    def answer(state):
        node.full_scale_rad = 10.0
        original(state)

    node._answer = answer
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep", command_timeout_s=0.05))
    summary = server.run()
    t.join(30)
    assert summary["link"]["rejected"].get("out_of_range", 0) > 0
    assert any("never closed" in w for w in summary["warnings"])
    assert any("flown in failsafe" in w for w in summary["warnings"])


HOUSEKEEPING = ("Heartbeat", "PlantAnnouncement", "Counters", "Guidance")


def test_realtime_housekeeping_waits_for_the_answer_so_it_never_delays_a_state_or_its_answer():
    """The --rt defect: housekeeping sent after a step lands ahead of the next state, and the
    autopilot's own heartbeat ahead of its answer; on one core the answer then missed the
    deadline and the PD's kick was held twice. Both ends now send it in the slack after the
    answer (the plant: after a step only when that period had no answer)."""
    scenario = replace(load_scenario("paper-nominal"), duration_s=2.5, rate_hz=200.0)  # heartbeats at 1, 2 s
    plant_link, ap_link = MemoryLink.pair()
    plant_log: list[tuple[str, str]] = []
    ap_log: list[tuple[str, str]] = []
    plant_link.tap = lambda rec: plant_log.extend((rec.direction, type(m).__name__) for m in rec.decoded)
    ap_link.tap = lambda rec: ap_log.extend((rec.direction, type(m).__name__) for m in rec.decoded)

    class LoggedServer(PlantServer):
        def _step(self, k, actuations, late_ns):
            answered = any(a.state_seq == k for a in actuations)
            plant_log.append(("step", "answered" if answered else "unanswered"))
            super()._step(k, actuations, late_ns)

    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    summary = LoggedServer(scenario, plant_link, ServerConfig(mode="realtime")).run()
    t.join(30)
    assert summary["outcome"] == "completed"
    assert sum(1 for entry in plant_log if entry == ("tx", "Heartbeat")) >= 4
    after_step = None  # what the last step was, until the next state goes out
    for direction, kind in plant_log:
        if direction == "step":
            after_step = kind
        elif direction == "tx" and kind == "VehicleState":
            after_step = None
        elif direction == "tx" and kind in HOUSEKEEPING and after_step == "answered":
            raise AssertionError(f"{kind} sent between an answered step and the next state")
    # The autopilot, while running, sends its heartbeat straight after an answer.
    first_answer = ap_log.index(("tx", "SwingCommand"))
    beats = [i for i, entry in enumerate(ap_log[:-1]) if entry == ("tx", "Heartbeat") and i > first_answer]
    assert beats and all(ap_log[i - 1] == ("tx", "SwingCommand") for i in beats)


def test_saturation_is_counted_per_channel_the_same_way_over_can_and_the_exact_link(tmp_path):
    """A command held at full scale is saturated whatever the transport: over CAN the DBC
    quantises it one step inside the stop, so the position limit alone never fires there."""
    import json

    scenario = load_scenario("realistic-gimbal")
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    out = tmp_path / "can.mcap"
    recorder = Recorder(out, {"scenario": {"json": json.dumps(scenario.to_dict())}, "run": {"label.controller": "pd"}})
    with CanLink(Node.PLANT, interface="virtual", channel=channel, tap=recorder.tap) as plant_link, \
            CanLink(Node.AUTOPILOT, interface="virtual", channel=channel) as ap_link:
        _, can = run_pair(scenario, plant_link, ap_link, "pd", recorder=recorder)
    recorder.close()
    plant_link, ap_link = MemoryLink.pair()
    _, exact = run_pair(scenario, plant_link, ap_link, "pd")
    from logs.loop_metrics import loop_results

    reviewed = loop_results(read_recording(out))["saturation_counts"]
    assert reviewed == can["plant"]["saturation_counts"]
    for ch, n in exact["plant"]["saturation_counts"].items():
        assert n > 0 and abs(can["plant"]["saturation_counts"][ch] - n) <= 2, (ch, can["plant"]["saturation_counts"])


def test_a_lockstep_answer_that_comes_after_its_period_is_counted_late():
    """A hand-written autopilot answers state 3 after the plant's timeout, then the states queued
    behind it: their periods were flown in failsafe meanwhile, so those answers never act, and
    each is counted (`after_its_period`), not lost from the summary; the loop then recovers."""
    import time

    from protocols.messages import SwingCommand, VehicleState

    scenario = replace(load_scenario("paper-nominal"), duration_s=1.0)
    plant_link, ap_link = MemoryLink.pair()
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep", command_timeout_s=0.05))
    done = threading.Event()

    def autopilot() -> None:
        while not done.is_set():
            got = ap_link.recv(0.05)
            if got is None or not isinstance(got.message, VehicleState):
                continue
            s = got.message
            if s.seq == 3:
                time.sleep(0.2)  # well past the 50 ms timeout
            ap_link.send(SwingCommand(s.seq, s.sim_time_us, 0.0, 0.0, 0.0))

    t = threading.Thread(target=autopilot, daemon=True)
    t.start()
    summary = server.run()
    done.set()
    t.join(5)
    assert summary["outcome"] == "completed" and summary["command_timeouts"] == 1
    late = summary["late_commands_by_reason"]
    assert late["after_its_period"] >= 1, late  # at least state 3's: the plant flew on a period a wait
    assert summary["late_commands"] == sum(late.values())
    assert summary["failsafe_engaged"] == 1 and summary["failsafe_steps"] < summary["steps"]  # it recovered
