"""The loop makes no reference cycles, on any of its paths.

Under `--rt` the plant and the autopilot freeze and disable their garbage collectors for the
run, so a cycle made per period would never be freed. Each test runs a loop with the collector
disabled, clears what start-up left at a warm-up point, drives the paths (failsafe engaged and
cleared, command timeouts, late and overtaken commands, rejections, deadline misses and
overruns, the status line) for thousands of periods, and then asks the collector what became
unreachable: nothing may have.
"""

from __future__ import annotations

import collections
import gc
import io
import threading
import time
from dataclasses import replace

import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.node import AutopilotNode, NodeConfig
from logs import pipe_records
from logs.recorder import McapSink
from plant_server.scenario import load_scenario
from plant_server.server import PlantServer, ServerConfig
from protocols.link import WireRecord
from protocols.memory import MemoryLink
from protocols.messages import VehicleState

pytestmark = pytest.mark.timeout(120)

WARMUP = 500


class GarbageProbe:
    """Collects at the warm-up state (what start-up left) and at the measured end; with
    DEBUG_SAVEALL the second collection keeps what it found, to name it in a failure."""

    def __init__(self, start_seq: int, end_seq: int) -> None:
        self.start_seq, self.end_seq = start_seq, end_seq
        self.found: int | None = None
        self.kinds: collections.Counter[str] = collections.Counter()

    def at_state(self, seq: int) -> None:
        if seq == self.start_seq:
            gc.collect()
        elif seq == self.end_seq:
            gc.set_debug(gc.DEBUG_SAVEALL)
            try:
                self.found = gc.collect()
                self.kinds.update(type(o).__name__ for o in gc.garbage)
            finally:
                gc.set_debug(0)
                gc.garbage.clear()


def fly(scenario, config: ServerConfig, probe: GarbageProbe, plant_faults=(), autopilot_faults=(),
        stall_every: int = 0, stall_s: float = 0.0) -> dict:
    records: list[bytes] = []

    def tap(record: WireRecord) -> None:
        records.append(pipe_records.encode_wire(record))
        if record.direction == "tx" and isinstance(record.decoded[0], VehicleState):
            seq = record.decoded[0].seq
            probe.at_state(seq)
            if stall_every and seq % stall_every == 0:
                time.sleep(stall_s)  # the plant stalled: the deadline is missed, or overrun

    plant_link, ap_link = MemoryLink.pair(tap_plant=tap)
    plant_link.inject_faults(list(plant_faults), seed=3)
    ap_link.inject_faults(list(autopilot_faults), seed=4)
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60))
    result: dict = {}
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        t = threading.Thread(target=lambda: result.setdefault("ap", node.run()), daemon=True)
        t.start()
        server = PlantServer(scenario, plant_link, config, log=io.StringIO())
        result["plant"] = server.run()
        t.join(30)
    finally:
        if was_enabled:
            gc.enable()
    assert not t.is_alive()
    result["records"] = records
    return result


def test_lockstep_through_failsafe_timeouts_late_and_rejected_commands_makes_no_cycles():
    scenario = replace(load_scenario("paper-coupled"), duration_s=3.0)
    probe = GarbageProbe(WARMUP, 2900)
    res = fly(scenario, ServerConfig(mode="lockstep", command_timeout_s=0.01, status_period_s=0.05), probe,
              plant_faults=("rx:drop=0.03", "rx:duplicate=0.05", "rx:reorder=0.05", "rx:corrupt=0.03"))
    plant = res["plant"]
    # Every path was taken after the warm-up as well as before it.
    assert plant["command_timeouts"] > 20 and plant["failsafe_engaged"] > 20
    assert plant["link"]["rejected"], plant["link"]
    assert probe.found == 0, probe.kinds.most_common(10)


def test_realtime_through_misses_overruns_and_overtaken_commands_makes_no_cycles():
    scenario = replace(load_scenario("paper-nominal"), duration_s=3.0)
    probe = GarbageProbe(WARMUP, 2900)
    res = fly(scenario, ServerConfig(mode="realtime", status_period_s=0.05, stale_after_periods=2), probe,
              autopilot_faults=("tx:delay=1.5ms+-1.2ms", "tx:reorder=0.05"), stall_every=97, stall_s=0.004)
    plant = res["plant"]
    assert plant["deadline_misses"] > 20 and plant["overruns"] > 20
    assert plant["watchdog_stale"] >= 1 or plant["late_commands"] >= 1
    assert probe.found == 0, probe.kinds.most_common(10)


def test_the_recorder_process_writing_a_run_makes_no_cycles(tmp_path):
    scenario = replace(load_scenario("paper-nominal"), duration_s=1.0)
    res = fly(scenario, ServerConfig(mode="lockstep", command_timeout_s=0.01), GarbageProbe(-1, -1),
              plant_faults=("rx:corrupt=0.05",))
    records = res["records"]
    assert len(records) > 2000
    sink = McapSink(tmp_path / "run.mcap", flush_interval_s=1.0)
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i, packed in enumerate(records):
            sink.handle(pipe_records.decode(packed))
            sink.handle(("j", "/events", i, {"kind": "deadline_miss", "seq": i, "detail": "1 us late"}))
            if i % 500 == 0:
                sink.flush()  # a chunk, and its index entry
            if i == WARMUP:
                gc.collect()
        gc.set_debug(gc.DEBUG_SAVEALL)
        found = gc.collect()
        kinds = collections.Counter(type(o).__name__ for o in gc.garbage)
    finally:
        gc.set_debug(0)
        gc.garbage.clear()
        if was_enabled:
            gc.enable()
    sink.finish()
    assert found == 0, kinds.most_common(10)
