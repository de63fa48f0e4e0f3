"""When each end of the loop polls its link before blocking (protocols/link.py: `spin_s`):
the plant through a lockstep run, the autopilot while states come faster than twice real
time, neither under a real-time policy unless asked, and the plant not while its recorder is
behind."""

from __future__ import annotations

import threading
from dataclasses import replace

import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from logs.flags import RECORDER_BEHIND_BYTES
from plant_server.scenario import load_scenario
from plant_server.server import POLL_AGAIN_BELOW_BYTES, PlantServer, ServerConfig
from protocols.memory import MemoryLink
from protocols.messages import Mode, VehicleState
from rig_support.process_tuning import running_realtime, spin_s

pytestmark = pytest.mark.timeout(120)

SPIN_S = 300e-6


def _state(seq: int, rate_hz: float = 1000.0) -> VehicleState:
    return VehicleState(seq, round(seq * 1e6 / rate_hz), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(("wall_gap_s", "polls"), [(100e-6, True), (400e-6, True), (600e-6, False),
                                                   (1e-3, False)])
def test_the_autopilot_polls_only_while_states_come_faster_than_twice_real_time(wall_gap_s, polls):
    _, ap_link = MemoryLink.pair()
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(lockstep_spin_s=SPIN_S))
    node._poll_if_lockstep(_state(0), 10.0)
    node._last_state = _state(0)
    assert ap_link.spin_s == 0.0  # one state says nothing of the pace
    node._poll_if_lockstep(_state(1), 10.0 + wall_gap_s)  # 1 ms of simulated time later
    assert ap_link.spin_s == (SPIN_S if polls else 0.0)


def test_a_repeated_state_leaves_the_polling_as_it_was():
    _, ap_link = MemoryLink.pair()
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(lockstep_spin_s=SPIN_S))
    node._last_state = _state(4)
    node._last_state_mono = 10.0
    ap_link.spin_s = SPIN_S
    node._poll_if_lockstep(_state(4), 10.5)  # no simulated time between them: no pace to judge
    assert ap_link.spin_s == SPIN_S


@pytest.mark.parametrize(("requested_us", "realtime", "expected_s"), [
    (None, False, 500e-6), (None, True, 0.0), (200, True, 200e-6), (0, False, 0.0), (250, False, 250e-6)])
def test_polling_is_off_under_a_real_time_policy_unless_asked_for(requested_us, realtime, expected_s):
    assert spin_s(requested_us, realtime, 500e-6) == expected_s


def test_the_policy_judged_is_the_one_granted():
    import os

    assert running_realtime() == (os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR))


def test_the_autopilot_stops_polling_in_failsafe_and_for_a_new_run():
    _, ap_link = MemoryLink.pair()
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(lockstep_spin_s=SPIN_S, stale_after_s=0.5))
    node._last_state = _state(0)
    node._last_state_mono = 10.0
    node._poll_if_lockstep(_state(1), 10.0001)
    assert ap_link.spin_s == SPIN_S
    node.mode = Mode.RUNNING
    node._watchdog(11.0)  # no state for longer than stale_after_s
    assert node.mode is Mode.FAILSAFE and ap_link.spin_s == 0.0
    ap_link.spin_s = SPIN_S
    node._new_run()
    assert ap_link.spin_s == 0.0


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_plant_polls_through_a_lockstep_run_and_never_in_realtime_or_after_it(mode):
    scenario = replace(load_scenario("paper-nominal"), duration_s=0.05)
    plant_link, ap_link = MemoryLink.pair()
    seen: list[float] = []
    plant_link.tap = lambda rec: seen.append(plant_link.spin_s) if rec.direction == "tx" and any(
        isinstance(m, VehicleState) for m in rec.decoded) else None
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    server = PlantServer(scenario, plant_link, ServerConfig(mode=mode, lockstep_spin_s=SPIN_S))
    assert server.run()["outcome"] == "completed"
    thread.join(30)
    assert not thread.is_alive()
    assert len(seen) == scenario.steps + 1 + server.countdown_periods
    assert set(seen) == ({SPIN_S} if mode == "lockstep" else {0.0})
    assert plant_link.spin_s == 0.0  # the drain and anything after the run block at once


class _Recorder:
    """A recorder whose backlog the test sets."""

    def __init__(self) -> None:
        self.backlog_bytes = 0
        self.events: list[str] = []

    def event(self, _time_ns: int, kind: str, **_fields: object) -> None:
        self.events.append(kind)


def test_the_plant_stops_polling_while_its_recorder_is_behind_and_polls_again_once_it_caught_up():
    plant_link, _ = MemoryLink.pair()
    server = PlantServer(load_scenario("paper-nominal"), plant_link,
                         ServerConfig(mode="lockstep", lockstep_spin_s=SPIN_S))
    recorder = _Recorder()
    server.recorder = recorder  # type: ignore[assignment]
    plant_link.spin_s = SPIN_S  # as the run sets it
    recorder.backlog_bytes = RECORDER_BEHIND_BYTES
    server._status_window(1.0)
    assert recorder.events == ["recorder_behind"] and plant_link.spin_s == 0.0
    recorder.backlog_bytes = RECORDER_BEHIND_BYTES // 2  # caught up, but not well down: still blocking
    server._status_window(2.0)
    assert recorder.events == ["recorder_behind", "recorder_caught_up"] and plant_link.spin_s == 0.0
    recorder.backlog_bytes = POLL_AGAIN_BELOW_BYTES - 1
    server._status_window(3.0)
    assert recorder.events == ["recorder_behind", "recorder_caught_up"] and plant_link.spin_s == SPIN_S
