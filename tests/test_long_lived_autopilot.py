"""A flight computer that stays up while the plant flies case after case: each new run starts
its controllers exactly as a fresh autopilot process does."""

from __future__ import annotations

import threading
import uuid
from dataclasses import replace

import numpy as np
import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from plant_server.scenario import load_scenario
from plant_server.server import PlantServer, ServerConfig
from protocols.can_link import CanLink
from protocols.mavlink_link import MavlinkLink
from protocols.memory import MemoryLink
from protocols.messages import Node

pytestmark = pytest.mark.timeout(180)


def _fly(plant_link, scenario):
    sent = []
    plant_link.tap = lambda rec: sent.extend(m for m in rec.decoded if type(m).__name__ == "VehicleState"
                                             and rec.direction == "tx")
    summary = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep", drain_s=0.2)).run()
    assert summary["outcome"] == "completed"
    return np.array([[s.phi_rad, s.psi_rad, s.theta_rad, s.w_x_rad_s] for s in sent])


def _runs_against(links, scenario, controller, runs, keep_running):
    """`runs` plant runs, each with a new plant link (a plant process per run), against one
    autopilot for all of them (keep_running) or a fresh one each."""
    out = []
    ap_link = None
    node_thread = None
    try:
        for _ in range(runs):
            plant_link, new_ap_link = links()
            if ap_link is None or not keep_running:
                if node_thread is not None:
                    node_thread.join(30)
                    ap_link.close()
                ap_link = new_ap_link
                node = AutopilotNode(ap_link, AutopilotConfig(controller),
                                     NodeConfig(max_runtime_s=60, exit_on_plant_stop=not keep_running))
                node_thread = threading.Thread(target=node.run, daemon=True)
                node_thread.start()
            elif new_ap_link is not None:
                new_ap_link.close()
            try:
                out.append(_fly(plant_link, scenario))
            finally:
                if plant_link is not _MEMORY[0]:
                    plant_link.close()
        if keep_running:
            node.request_stop("test")
        node_thread.join(30)
    finally:
        if ap_link is not None:
            ap_link.close()
    return out


_MEMORY: list = [None]


def _memory():
    """One in-memory pair for every run (it carries no sequence state to restart)."""
    if _MEMORY[0] is None:
        _MEMORY[:] = MemoryLink.pair()
    return _MEMORY[0], _MEMORY[1]


def _can_factory():
    channel = f"hil-{uuid.uuid4().hex[:8]}"
    return lambda: (CanLink(Node.PLANT, interface="virtual", channel=channel),
                    CanLink(Node.AUTOPILOT, interface="virtual", channel=channel))


def _mavlink_factory():
    from hil.rig.processes import free_udp_port

    port = free_udp_port()
    return lambda: (MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{port}"),
                    MavlinkLink(Node.AUTOPILOT, f"udpout:127.0.0.1:{port}"))


def _memory_factory():
    _MEMORY[0] = None
    return _memory


@pytest.mark.parametrize("factory", [_memory_factory, _can_factory, _mavlink_factory], ids=["memory", "can", "mavlink"])
@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_runs_against_one_long_lived_autopilot_equal_runs_against_fresh_ones(factory, controller):
    scenario = replace(load_scenario("paper-nominal"), duration_s=0.5)
    long_lived = _runs_against(factory(), scenario, controller, 3, keep_running=True)
    fresh = _runs_against(factory(), scenario, controller, 3, keep_running=False)
    for a, b in zip(long_lived, fresh):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(long_lived[0], long_lived[2])
