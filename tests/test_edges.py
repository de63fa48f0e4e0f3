"""The edges: pacing, watchdog and stops in-process, bad numbers and files at every entry,
non-finite deflections, a recorder that is slow, torn or dead, and the import bans."""

from __future__ import annotations

import ast
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.config import ConfigError, load_autopilot_config
from autopilot.node import AutopilotNode, NodeConfig
from hil.cli import main as hil_main
from hil.robustness.fuzz import run_fuzz
from logs.recorder import SLOW_ENV, Recorder
from logs.recording import read_recording
from plant_server import pacing
from plant_server.actuator import SwingLimiter
from plant_server.scenario import ScenarioError, load_scenario
from plant_server.server import PlantServer, ServerConfig
from protocols.memory import MemoryLink
from protocols.messages import Guidance, Health, Heartbeat, Mode, Node, PlantAnnouncement, VehicleState

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


# -- pacing -----------------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.now = 10**9

    def monotonic_ns(self) -> int:
        return self.now


def test_pacer_counts_misses_and_reanchors_after_an_overrun(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(pacing, "time", clock)
    p = pacing.RealtimePacer(1e-3)  # 1 ms, miss tolerance 100 us
    first = p.start()
    assert first == clock.now + 1_000_000
    clock.now = first + 50_000  # 50 us late: on time
    assert p.mark_step() == 50_000 and p.stats.misses == 0 and p.deadline_ns == first + 1_000_000
    clock.now = p.deadline_ns + 300_000  # 300 us late: a miss, the schedule keeps its grid
    second = p.deadline_ns
    assert p.mark_step() == 300_000 and p.stats.misses == 1 and p.deadline_ns == second + 1_000_000
    clock.now = p.deadline_ns + 2_500_000  # more than a period late: an overrun, re-anchored to now
    assert p.mark_step() == 2_500_000 and p.stats.overruns == 1 and p.deadline_ns == clock.now + 1_000_000
    lateness = p.stats.lateness_ns
    assert p.stats.periods == 3 and len(lateness) == 3
    assert lateness.percentiles_us((0, 100)) == [50.0, 2500.0]


# -- the server loop in-process -----------------------------------------------------------------
def _node_thread(ap_link, **kw):
    node = AutopilotNode(ap_link, AutopilotConfig("pd"), NodeConfig(max_runtime_s=60, **kw))
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(node.run()), daemon=True)
    t.start()
    return node, t, out


def test_realtime_watchdog_engages_when_the_autopilot_stops_and_a_signal_stops_the_run():
    scenario = replace(load_scenario("paper-nominal"), rate_hz=200.0, duration_s=30.0, countdown_s=0.0)
    plant_link, ap_link = MemoryLink.pair()
    node, t, _ = _node_thread(ap_link, exit_on_plant_stop=False)
    server = PlantServer(scenario, plant_link, ServerConfig(mode="realtime", stale_after_periods=5))
    threading.Timer(0.5, lambda: node.request_stop("test")).start()
    threading.Timer(1.0, lambda: server.request_stop("SIGTERM")).start()
    summary = server.run()
    t.join(10)
    assert summary["outcome"] == "stopped by SIGTERM" and 50 < summary["steps"] < 6000
    assert summary["watchdog_stale"] == 1 and summary["failsafe_engaged"] == 1
    assert summary["failsafe_steps"] > 0 and summary["late_commands"] == 0


def test_a_stop_during_a_lockstep_wait_is_not_a_lost_command():
    scenario = replace(load_scenario("paper-nominal"), duration_s=1.0)
    plant_link, ap_link = MemoryLink.pair()
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))  # alive, never answers
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep", command_timeout_s=30.0))
    threading.Timer(0.3, lambda: server.request_stop("SIGINT")).start()
    t0 = time.monotonic()
    summary = server.run()
    assert time.monotonic() - t0 < 20
    assert summary["outcome"] == "stopped by SIGINT"
    assert summary["command_timeouts"] == 0 and summary["failsafe_engaged"] == 0 and summary["steps"] == 0


def _heard(link: MemoryLink) -> list[type]:
    """The types of what arrived at `link`, until 50 ms pass with nothing."""
    out = []
    while (got := link.recv(0.05)) is not None:
        out.append(type(got.message))
    return out


def _announced() -> tuple[PlantServer, MemoryLink]:
    """A lockstep plant that an autopilot's first (WAITING) heartbeat has reached: it answered
    with its heartbeat, the announcement and the reference."""
    plant_link, ap_link = MemoryLink.pair()
    server = PlantServer(load_scenario("paper-nominal"), plant_link, ServerConfig(mode="lockstep"))
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))
    server._handle_one(1.0)
    assert _heard(ap_link) == [Heartbeat, PlantAnnouncement, Guidance]
    return server, ap_link


def test_a_restarted_autopilot_gets_the_announcement_and_the_reference_again():
    server, ap_link = _announced()
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.RUNNING, Health.OK))
    server._handle_one(1.0)
    assert _heard(ap_link) == []  # a running autopilot is not told again
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.OK))  # restarted: waiting again
    server._handle_one(1.0)
    assert _heard(ap_link) == [Heartbeat, PlantAnnouncement, Guidance]


def test_an_autopilot_back_after_its_heartbeats_stopped_gets_the_announcement_at_once():
    """Found by a read of the wire contract: the lost flag was cleared before it was tested, so
    an autopilot whose heartbeats came back (RUNNING) waited for the periodic sends."""
    server, ap_link = _announced()
    server._autopilot_lost = True  # as _periodic sets it after heartbeat_lost_after_s of silence
    ap_link.send(Heartbeat(Node.AUTOPILOT, Mode.RUNNING, Health.OK))
    server._handle_one(1.0)
    assert _heard(ap_link) == [Heartbeat, PlantAnnouncement, Guidance]
    assert not server._autopilot_lost


def test_the_no_autopilot_message_names_what_was_heard(free_udp_port):
    from pymavlink import mavutil

    from protocols.mavlink_link import MavlinkLink

    with MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{free_udp_port}") as link:
        server = PlantServer(load_scenario("paper-nominal"), link,
                             ServerConfig(mode="lockstep", wait_for_autopilot_s=1.0))
        generic = mavutil.mavlink_connection(f"udpout:127.0.0.1:{free_udp_port}", source_system=1)
        threading.Timer(0.2, lambda: generic.mav.heartbeat_send(0, 0, 0, 0, 0)).start()
        with pytest.raises(Exception, match=r"system 1 .*own") as info:
            server.run()
        generic.close()
    assert "no autopilot heartbeat within 1 s" in str(info.value) and "MAV_TYPE 0" in str(info.value)


# -- non-finite deflections -------------------------------------------------------------------
def test_the_limiter_never_applies_a_non_finite_command():
    limiter = SwingLimiter(0.2)
    assert limiter((0.1, -0.05, 0.3)) == (0.1, -0.05, 0.2)
    assert limiter((math.nan, math.inf, -math.inf)) == (0.1, -0.05, 0.2)  # each channel holds
    assert limiter.non_finite_counts == {"pitch": 1, "yaw": 1, "roll": 1}


def test_the_autopilot_sends_nothing_for_a_non_finite_output():
    plant_link, ap_link = MemoryLink.pair()
    node = AutopilotNode(ap_link, AutopilotConfig("pd"))
    node.reference, node.full_scale_rad, node.rate_hz = (1.0, 0.0, 0.0), 0.2, 1000.0
    node.autopilot = lambda ref, angles, dt: (math.nan, 0.0, 0.0)
    node._answer(VehicleState(0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert plant_link.recv(0.1) is None and node.stats.non_finite == 1 and node.stats.answered == 0


def test_a_mistyped_memory_unit_is_a_rejection_not_an_exception():
    _, ap_link = MemoryLink.pair()
    ap_link.inject(b'{"type":"VehicleState","seq":"7","sim_time_us":0,"phi_rad":0,"psi_rad":0,"theta_rad":0,'
                   b'"w_x_rad_s":0,"w_y_rad_s":0,"w_z_rad_s":0}')
    ap_link.inject(b'{"type":"Guidance","pitch_rad":[1],"yaw_rad":0,"roll_rad":0}')
    assert ap_link.recv(0.2) is None and ap_link.counters.rejected["malformed"] == 2


# -- numbers and files at the entries -----------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["plant-server", "--rate-hz", "0"], ["plant-server", "--duration-s", "0"], ["plant-server", "--rate-hz", "inf"],
    ["plant-server", "--duration-s", "nan"], ["plant-server", "--stale-after-periods", "-1"],
    ["plant-server", "--sched-fifo", "100"], ["autopilot", "--stale-after-s", "-0.5"],
    ["hil", "rehearse", "--duration-s", "0"], ["hil", "rehearse", "--port", "70000"],
    ["hil", "bench", "codecs", "--n", "0"],
])
def test_every_cli_number_is_checked(argv):
    module = {"plant-server": "plant_server.cli", "autopilot": "autopilot.cli", "hil": "hil.cli"}[argv[0]]
    proc = subprocess.run([sys.executable, "-m", module, *argv[1:]], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "must be" in proc.stderr


def test_a_bad_fault_spec_names_file_and_key_everywhere(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[faults]\nspecs = ["rx:delay=1.2.3ms"]\n')
    with pytest.raises(ScenarioError, match=r"bad\.toml: \[faults\] specs: .*1\.2\.3ms"):
        load_scenario(str(bad))
    for argv in (["simulate", "--scenario", str(bad)], ["rehearse", "--scenario", str(bad)]):
        assert hil_main(argv) == 2
        assert "[faults] specs" in capsys.readouterr().err
    proc = subprocess.run([sys.executable, "-m", "plant_server.cli", "--scenario", str(bad)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "bad.toml: [faults] specs" in proc.stderr


def test_a_fault_spec_refused_after_the_link_opened_closes_it(free_udp_port, capsys):
    """--fault is checked once the link is open (it wraps the link): refused, the plant exits 2
    and gives its port back (run in-process, so a socket left open would still hold it)."""
    import socket

    from plant_server.cli import main as plant_main

    argv = ["--mavlink", f"udpin:127.0.0.1:{free_udp_port}", "--fault", "rx:melt=0.1", "--quiet"]
    assert plant_main(argv) == 2
    assert "melt" in capsys.readouterr().err
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(("127.0.0.1", free_udp_port))  # OSError (address in use) if the plant kept it


def test_the_faults_section_reaches_the_plant_link():
    s = load_scenario(str(REPO / "tests" / "data" / "faulty.toml"))
    assert s.faults == ("rx:drop=0.1", "tx:delay=2ms+-1ms") and s.fault_seed == 3


def test_hil_simulate_of_a_diverging_scenario_exits_1_with_time_and_state(tmp_path, capsys):
    path = tmp_path / "diverge.toml"
    path.write_text("[coupling]\ninertia = true\nkinematic = true\n[command]\nyaw_rad = 1.45\nroll_rad = 0.5\n")
    assert hil_main(["simulate", "--scenario", str(path)]) == 1
    err = capsys.readouterr().err
    assert "diverged" in err and "t = " in err and "phi/psi/theta" in err


@pytest.mark.parametrize(("transport", "command"), [("mavlink", "yaw_rad = 2.0"), ("mavlink", "pitch_rad = 3.5"),
                                                    ("can", "roll_rad = 3.5")])
def test_commands_the_transport_cannot_carry_are_refused(tmp_path, capsys, transport, command):
    path = tmp_path / "far.toml"
    path.write_text(f"[command]\n{command}\n")
    assert hil_main(["rehearse", "--scenario", str(path), "--transport", transport]) == 2
    assert f"[command] {command.split()[0]}" in capsys.readouterr().err


@pytest.mark.parametrize(("text", "message"), [
    ("[pd]\nkp = 'x'\n", r"\[pd\] kp: expected a finite number"),
    ("[pd]\nkp = nan\n", r"\[pd\] kp: expected a finite number"),
    ("[pd]\nderivative_on_measurement = 1\n", r"\[pd\] derivative_on_measurement: expected true or false"),
    ("[pd]\ngain = 1.0\n", r"\[pd\] gain: unknown key"),
    ("[fuzzy]\nerror_centers_rad = 0.5\n", r"\[fuzzy\] error_centers_rad: expected a list"),
    ("[fuzzy]\nerror_centers_rad = [1, 2]\n", r"config\.toml: "),
    ("[other]\n", r"other: unknown key"),
    ("pd = [", r"cannot read"),
])
def test_autopilot_config_errors_name_file_and_key(tmp_path, text, message):
    path = tmp_path / "config.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_autopilot_config(str(path), "pd")


def test_autopilot_config_missing_file():
    with pytest.raises(ConfigError, match="no such config file"):
        load_autopilot_config("/nonexistent/config.toml", "pd")


# -- the recorder -----------------------------------------------------------------------------
def _events(path: Path) -> list[dict]:
    return [e for e in read_recording(path).events if e["kind"] == "probe"]


def test_short_pipe_writes_never_tear_a_record(tmp_path, monkeypatch):
    import logs.recorder as recorder_module

    real_write = os.write

    def stingy(fd: int, data) -> int:  # what a signal or a full pipe does to a write
        return real_write(fd, bytes(data[:37]))

    monkeypatch.setattr(recorder_module.os, "write", stingy)
    rec = Recorder(tmp_path / "torn.mcap")
    for i in range(300):
        rec.event(i, "probe", detail="x" * (i % 50))
        rec.commit()
    rec.close()
    assert rec.failed is None
    assert [e["detail"] for e in _events(tmp_path / "torn.mcap")] == ["x" * (i % 50) for i in range(300)]


def test_the_recorder_says_what_it_wrote_and_the_cpu_it_took(tmp_path):
    """The count the plant reports is the file's (the mcap library's statistics), and the CPU the
    recorder process took serving the run is said: more than nothing, and no more than the wall
    time it ran (one thread)."""
    from mcap.reader import make_reader

    t0 = time.monotonic()
    rec = Recorder(tmp_path / "said.mcap")
    for i in range(3_000):
        rec.event(i, "probe", detail="w" * 80)
        rec.commit()
    rec.close()
    wall_s = time.monotonic() - t0
    with (tmp_path / "said.mcap").open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert rec.failed is None and rec.written == stats.message_count == 3_000
    assert rec.cpu_s is not None and 0.0 < rec.cpu_s <= wall_s


def test_a_slow_recorder_never_delays_the_loop_and_loses_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(SLOW_ENV, "0.2")
    rec = Recorder(tmp_path / "slow.mcap")
    worst = 0.0
    for i in range(8_000):  # 2.7 MB: more than the 1 MiB pipe holds
        rec.event(i, "probe", detail="y" * 300)
        t0 = time.perf_counter()
        rec.commit()
        worst = max(worst, time.perf_counter() - t0)
    assert rec.backlog_bytes > 0  # the recorder did fall behind
    assert worst < 0.05  # a non-blocking write: only a defect (a blocking one) waits 200 ms here
    rec.close()
    assert rec.failed is None and rec.dropped == 0 and len(_events(tmp_path / "slow.mcap")) == 8_000


def test_a_full_backlog_drops_whole_records_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv(SLOW_ENV, "0.2")
    rec = Recorder(tmp_path / "full.mcap", max_backlog_bytes=300_000)
    for i in range(20_000):
        rec.event(i, "probe", detail="z" * 100)
        rec.commit()
    assert rec.dropped > 0
    rec.close()
    run = read_recording(tmp_path / "full.mcap")
    probes = [e for e in run.events if e["kind"] == "probe"]
    assert len(probes) == 20_000 - rec.dropped and rec.failed is None
    assert any(e["kind"] == "recorder_overflow" for e in run.events)


def test_a_dead_recorder_ends_the_run_cleanly_with_stopped_sent(tmp_path):
    scenario = replace(load_scenario("paper-nominal"), rate_hz=200.0, duration_s=20.0)
    plant_link, ap_link = MemoryLink.pair()
    rec = Recorder(tmp_path / "dead.mcap")
    plant_link.tap = rec.tap
    _, t, ap_summary = _node_thread(ap_link)
    server = PlantServer(scenario, plant_link, ServerConfig(mode="lockstep"), rec)
    threading.Timer(0.5, lambda: rec._proc.kill()).start()
    summary = server.run()
    t.join(10)
    rec.close()
    assert summary["outcome"].startswith("recording failed") and summary["steps"] < 4000
    assert any("recording failed" in w for w in summary["warnings"])
    assert ap_summary["outcome"] == "plant stopped"  # the plant said STOPPED before it went


def test_close_of_a_stuck_recorder_returns_within_its_timeout(tmp_path):
    rec = Recorder(tmp_path / "stuck.mcap")
    os.kill(rec._proc.pid, signal.SIGSTOP)
    try:
        for i in range(5000):
            rec.event(i, "probe", detail="w" * 500)
            rec.commit()
        t0 = time.monotonic()
        rec.close(timeout_s=1.0)
        assert time.monotonic() - t0 < 10 and rec.failed is not None
    finally:
        if rec._proc.poll() is None:
            os.kill(rec._proc.pid, signal.SIGKILL)


def test_the_recorder_runs_in_its_own_session(tmp_path):
    rec = Recorder(tmp_path / "session.mcap")
    try:
        assert os.getsid(rec._proc.pid) == rec._proc.pid != os.getsid(0)
    finally:
        rec.close()


# -- fuzzing, at a small N ---------------------------------------------------------------------
def test_fuzz_no_exception_escapes_any_decoder():
    doc = run_fuzz(3000, seed=1)
    for name, d in doc.items():
        assert d["exceptions"] == 0, (name, d["exception_kinds"])
        assert d["units"] == 3000 and d["accepted"] > 0 and d["rejected_total"] > 0, name


# -- import bans -------------------------------------------------------------------------------
def _imports(package: str) -> set[str]:
    out = set()
    for path in (REPO / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                out |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize(("package", "banned"), [
    ("plant_server", {"autopilot"}), ("autopilot", {"plant_server"}), ("protocols", {"plant_server", "autopilot"}),
])
def test_import_bans(package, banned):
    assert not (_imports(package) & banned), f"{package} imports {_imports(package) & banned}"
