"""The two-process rehearsal: real processes over MAVLink/UDP on 127.0.0.1 (lockstep for
the functional checks, so they are deterministic), MCAP recording, faults."""

from __future__ import annotations

import itertools
import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from autopilot.attitude import AutopilotConfig
from hil.offline.simulate import simulate
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.loop_metrics import run_results
from logs.recording import read_recording
from plant_server.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)



def spawn(procs, module: str, *args: str, **kw) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", module, *args], cwd=REPO, **kw)
    procs.append(p)
    return p


# Float32 on the wire: the autopilot sees angles to ~1e-7 rad and the plant gets deflections
# to 400 rad x 2^-24 = 2.4e-5 rad; through the PD's derivative (kd/dt = 351) the angle rounding
# is worth ~4e-5 rad of deflection. Either moves the pitch by well under 1e-4 rad.
FLOAT32_PITCH_TOLERANCE_RAD = 1e-4


@pytest.mark.parametrize(("scenario", "controller"), [("paper-nominal", "pd"), ("paper-coupled", "fuzzy"),
                                                      ("realistic-flight", "pd")])
def test_lockstep_mavlink_reproduces_offline_simulation(tmp_path, free_udp_port, scenario, controller):
    """The same scenario offline and through the two-process rig: equal within the wire's
    float32 (with realism: the same servo, sensor noise streams, gust and schedule)."""
    out = tmp_path / "run.mcap"
    res = run_rehearsal(Rehearsal(scenario, "mavlink", "lockstep", controller, str(out), free_udp_port, quiet=True))
    assert res["exit_status"] == {"plant": 0, "autopilot": 0}
    run = read_recording(out)
    offline = simulate(load_scenario(scenario), AutopilotConfig(controller))
    judged, _ = run.judged_states  # the true attitude where a sensor model is on
    theta = judged["theta_rad"][np.argsort(judged["seq"])]
    assert theta.shape == offline.angle("pitch").shape
    assert np.max(np.abs(theta - offline.angle("pitch"))) < FLOAT32_PITCH_TOLERANCE_RAD
    assert np.max(np.abs(theta - offline.angle("pitch"))) > 0.0  # the wire really was in the loop
    ours, theirs = res["results"][controller]["pitch"], offline.metrics()["pitch"]
    assert ours["sse"] == pytest.approx(theirs["sse"], abs=1e-4)
    assert ours["overshoot"] == pytest.approx(theirs["overshoot"], abs=1e-3)


def _states(path):
    run = read_recording(path)
    order = np.argsort(run.states["seq"])
    return np.column_stack([run.states[k][order] for k in ("phi_rad", "psi_rad", "theta_rad", "w_x_rad_s")])


def test_two_lockstep_runs_give_identical_state_sequences(tmp_path, free_udp_port):
    paths = []
    for i in range(2):
        paths.append(tmp_path / f"run{i}.mcap")
        res = run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "pd", str(paths[-1]), free_udp_port,
                                      duration_s=1.0, quiet=True))
        assert res["exit_status"]["plant"] == 0
    a, b = _states(paths[0]), _states(paths[1])
    assert a.shape == (1001, 4)
    np.testing.assert_array_equal(a, b)


def test_every_message_sent_by_either_process_is_recorded_once(tmp_path, free_udp_port):
    out = tmp_path / "run.mcap"
    res = run_rehearsal(Rehearsal("paper-nominal", "mavlink", "lockstep", "fuzzy", str(out), free_udp_port,
                                  duration_s=1.0, quiet=True))
    plant, ap = res["plant"]["link"], res["autopilot"]["link"]
    run = read_recording(out)
    assert run.complete
    for kind, n in plant["sent"].items():
        assert run.topics[f"/tx/{kind}"] == n, kind
    for kind, n in ap["sent"].items():
        assert run.topics[f"/rx/{kind}"] == n, kind
    assert run.topics["/raw/tx"] == plant["tx_units"] and run.topics["/raw/rx"] == ap["tx_units"]
    assert plant["rejected"] == {} and ap["rejected"] == {}
    assert sorted(run.commands["state_seq"].tolist()) == list(range(1001))


def test_recording_metadata_and_schemas(tmp_path, free_udp_port):
    from mcap.reader import make_reader

    out = tmp_path / "run.mcap"
    run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "pd", str(out), free_udp_port, duration_s=0.2,
                            quiet=True))
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["scenario"]["json"])["command"]["yaw_rad"] == 0.75
    assert meta["run"]["mode"] == "lockstep" and meta["run"]["label.controller"] == "pd"
    assert "pymavlink" in meta["versions"] and "to_wall_time" in meta["clock"]
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert set(schemas["VehicleState"]["properties"]) >= {"seq", "theta_rad", "w_z_rad_s"}
    encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert encodings["/raw/tx"] == "mavlink2" and encodings["/tx/VehicleState"] == "json"
    assert summary.statistics.message_count > 1000 and summary.chunk_indexes


def _start_pair(procs, port, tmp_path, *plant_args, autopilot_args=()):
    rec = tmp_path / "run.mcap"
    summary = tmp_path / "plant.json"
    ready = tmp_path / "ready"
    plant = spawn(procs, "plant_server.cli", "--mavlink", f"udpin:127.0.0.1:{port}", "--record", str(rec),
                  "--summary-json", str(summary), "--ready-file", str(ready), *plant_args,
                  stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    ap = spawn(procs, "autopilot.cli", "--mavlink", f"udpout:127.0.0.1:{port}", "--quiet", *autopilot_args)
    return plant, ap, rec, summary


def _await_connected(plant, timeout_s=60.0):
    """Read the plant's log until it says the autopilot connected (its readiness signal), so that
    what a test does to the autopilot next is not done to one still starting."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        ready, _, _ = select.select([plant.stderr], [], [], left)
        line = plant.stderr.readline() if ready else ""
        if "autopilot_connected" in line:
            return
        if ready and not line:
            break  # the plant exited
    raise AssertionError(f"the plant saw no autopilot connect within {timeout_s:g} s")


def _step_records(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/plant/step"])]


def test_the_ready_file_says_ready_then_connected(procs, tmp_path, free_udp_port):
    """A launcher's two signals: 'ready' once the plant listens, 'connected' only once an autopilot
    has connected (the faults campaign waits on it before it kills either process)."""
    from hil.rig.processes import wait_until_connected, wait_until_ready

    ready = tmp_path / "ready"
    plant = spawn(procs, "plant_server.cli", "--mavlink", f"udpin:127.0.0.1:{free_udp_port}", "--mode", "lockstep",
                  "--duration-s", "0.2", "--quiet", "--ready-file", str(ready), stderr=subprocess.PIPE, text=True)
    assert wait_until_ready(plant, ready, 60)
    assert ready.read_text().splitlines() == ["ready"]
    assert not wait_until_connected(plant, ready, 0.5)  # no autopilot yet
    spawn(procs, "autopilot.cli", "--mavlink", f"udpout:127.0.0.1:{free_udp_port}", "--quiet")
    assert wait_until_connected(plant, ready, 60)
    assert ready.read_text().splitlines() == ["ready", "connected"]
    _, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err


def test_autopilot_killed_then_restarted_failsafe_and_recovery(procs, tmp_path, free_udp_port):
    stale_after = 5
    # 9 s: the restarted autopilot's start-up (1-1.5 s here under load) must leave most of the
    # run flown normally, or the plant rightly ends with exit 4 (over half in failsafe).
    plant, ap, rec, summary = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "200",
                                          "--duration-s", "9", "--stale-after-periods", str(stale_after))
    _await_connected(plant)
    time.sleep(2.0)
    ap.send_signal(signal.SIGKILL)
    ap.wait(10)
    time.sleep(1.5)
    spawn(procs, "autopilot.cli", "--mavlink", f"udpout:127.0.0.1:{free_udp_port}", "--quiet")
    _, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err
    steps = _step_records(rec)
    engaged = [i for i, s in enumerate(steps) if s["failsafe"]]
    assert engaged, "failsafe never engaged"
    first = engaged[0]
    last_fresh = max(i for i in range(first) if steps[i]["command_seq"] is not None)
    # detected within the stated bound: at most stale_after periods of holding, then failsafe
    assert first - last_fresh <= stale_after + 1
    recovered = [i for i in range(engaged[-1] + 1, len(steps)) if steps[i]["command_seq"] is not None]
    assert recovered and steps[-1]["command_seq"] is not None, "loop did not recover"
    run = read_recording(rec)
    kinds = [e["kind"] for e in run.events]
    assert kinds.index("watchdog_stale") < kinds.index("failsafe_engaged") < kinds.index("failsafe_cleared")
    s = json.loads(summary.read_text())
    assert s["failsafe_engaged"] >= 1 and s["steps"] == 1800
    assert np.all(np.isfinite(run.states["theta_rad"]))
    # hold policy: while in failsafe the plant applied the last valid command
    held = steps[first]["applied_rad"]
    assert held == steps[last_fresh]["applied_rad"]


def test_neutral_failsafe_applies_zero_swing(procs, tmp_path, free_udp_port):
    plant, ap, rec, _ = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "200",
                                    "--duration-s", "2", "--failsafe", "neutral")
    _await_connected(plant)  # (a bare second's sleep killed an autopilot still starting on a loaded machine)
    time.sleep(1.0)
    ap.kill()
    plant.communicate(timeout=60)
    steps = _step_records(rec)
    failsafe = [s for s in steps if s["failsafe"]]
    assert failsafe and all(s["applied_rad"] == [0.0, 0.0, 0.0] for s in failsafe)


def test_sigkill_of_the_plant_leaves_a_finished_recording(procs, tmp_path, free_udp_port):
    plant, ap, rec, _ = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "250",
                                    "--duration-s", "30")
    time.sleep(2.5)
    plant.send_signal(signal.SIGKILL)
    plant.wait(10)
    ap.kill()
    deadline = time.monotonic() + 30
    run = None
    while time.monotonic() < deadline:  # the recorder process finishes the file once its pipe closes
        run = read_recording(rec)
        if run.complete:
            break
        time.sleep(0.2)
    assert run is not None and run.complete
    assert len(run.states["seq"]) > 100 and np.all(np.diff(np.sort(run.states["seq"])) == 1)
    # A finished file, but not a finished run: the review says so and exits "partial".
    review = subprocess.run([sys.executable, "-m", "hil.cli", "review", str(rec)], cwd=REPO, capture_output=True,
                            text=True, timeout=60)
    assert review.returncode == 3 and "ended early" in review.stdout, review.stdout + review.stderr


def test_recording_cut_by_sigkill_of_everything_is_readable_to_its_last_chunk(procs, tmp_path, free_udp_port):
    plant, ap, rec, _ = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "250",
                                    "--duration-s", "30")
    _await_connected(plant)
    time.sleep(3.0)
    children = Path(f"/proc/{plant.pid}/task/{plant.pid}/children").read_text().split()
    assert children, "the recorder process is a child of the plant"
    for pid in children:
        os.kill(int(pid), signal.SIGKILL)
    plant.send_signal(signal.SIGKILL)
    plant.wait(10)
    ap.kill()
    run = read_recording(rec)
    assert not run.complete and any("cut short" in w for w in run.warnings)
    assert len(run.states["seq"]) > 100  # everything up to the last flushed chunk
    results = run_results(run)
    assert results["loop"]["latency"]["samples"] > 100


def test_realtime_smoke_250hz_2s(procs, tmp_path, free_udp_port):
    """Timing is not asserted (shared machines); the run must complete and print its figures."""
    plant, _, _rec, summary = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "250",
                                         "--duration-s", "2")
    _, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["outcome"] == "completed" and s["steps"] == 500
    assert "latency p50" in err and "deadline misses" in err
    print(f"\nrealtime 250 Hz smoke: latency p50 {s['latency_p50_us']:.0f} us, p99 {s['latency_p99_us']:.0f} us, "
          f"misses {s['deadline_misses']}, lateness p99 {s['lateness_p99_us']:.0f} us")


def _rogue_packets(n_nan: int, time_usec: int) -> list[bytes]:
    rogue = mavlink2.MAVLink(None, srcSystem=77, srcComponent=1)
    out = []
    for _ in range(n_nan):
        controls = [math.nan] + [0.0] * 15
        out.append(bytes(mavlink2.MAVLink_hil_actuator_controls_message(time_usec, controls, 0, 0).pack(rogue)))
        rogue.seq = (rogue.seq + 1) % 256
    return out


def test_garbage_and_nan_commands_during_a_run_are_rejected_and_counted(procs, tmp_path, free_udp_port):
    import socket

    plant, _ap, rec, summary = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "200",
                                          "--duration-s", "3")
    time.sleep(1.0)
    n_garbage, n_nan = 40, 25
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(n_garbage):
            s.sendto(bytes([0x55 + i % 7]) * (10 + i), ("127.0.0.1", free_udp_port))
        for pkt in _rogue_packets(n_nan, 1000 * 200):  # echoes a state the plant did send
            s.sendto(pkt, ("127.0.0.1", free_udp_port))
    _, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err
    rejected = json.loads(summary.read_text())["link"]["rejected"]
    assert rejected.get("non_finite") == n_nan
    assert rejected.get("garbage", 0) == n_garbage
    run = read_recording(rec)
    assert sum(1 for e in run.events if e["kind"] == "rejected") == n_nan + n_garbage
    assert np.all(np.isfinite(run.states["theta_rad"])) and np.all(np.isfinite(run.steps["delta_theta_rad"]))
    assert run_results(run)["results"]["autopilot"]["pitch"]["sse"] == pytest.approx(0.1265, abs=2e-3)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly_and_finalises_the_recording(procs, tmp_path, free_udp_port, sig):
    plant, ap, rec, summary = _start_pair(procs, free_udp_port, tmp_path, "--mode", "realtime", "--rate-hz", "250",
                                          "--duration-s", "60")
    time.sleep(2.0)
    plant.send_signal(sig)
    _, err = plant.communicate(timeout=30)
    assert plant.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["outcome"] == f"stopped by {signal.Signals(sig).name}" and 0 < s["steps"] < 15000
    run = read_recording(rec)
    assert run.complete and not run.warnings
    assert ap.wait(10) == 0  # the autopilot left when the plant said STOPPED


def test_recording_passes_doctor_style_checks(tmp_path, free_udp_port):
    """What `mcap doctor` checks, with the mcap library (the Go CLI is not installable here):
    chunk CRCs, that the indexes and statistics agree with the messages actually stored,
    and that messages on each channel are in log-time order with their sequence numbers."""
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    out = tmp_path / "run.mcap"
    run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "fuzzy", str(out), free_udp_port,
                            duration_s=0.5, quiet=True))
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    with out.open("rb") as f:  # decompresses every chunk and checks its CRC (raises on a bad one)
        inner = list(StreamReader(f, skip_magic=False, validate_crcs=True).records)
    with out.open("rb") as f:
        chunks = [r for r in StreamReader(f, skip_magic=False, emit_chunks=True).records if isinstance(r, Chunk)]
    assert inner and all(c.uncompressed_crc != 0 for c in chunks)
    assert len(chunks) == len(summary.chunk_indexes) == summary.statistics.chunk_count
    per_channel: dict[int, list] = {}
    with out.open("rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            per_channel.setdefault(channel.id, []).append((msg.log_time, msg.sequence))
    assert sum(len(v) for v in per_channel.values()) == summary.statistics.message_count
    for cid, msgs in per_channel.items():
        assert len(msgs) == summary.statistics.channel_message_counts[cid]
        assert [s for _, s in msgs] == list(range(len(msgs)))
        assert all(a <= b for (a, _), (b, _) in itertools.pairwise(msgs))
    assert summary.statistics.message_start_time <= summary.statistics.message_end_time


def test_autopilot_deploys_without_the_plant_side():
    code = ("import sys, autopilot.cli, autopilot.node, autopilot.config, protocols.config, "
            "protocols.mavlink_link, protocols.can_link; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('plant_server', 'logs', 'hil', 'scenarios')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("filtered", [False, True])
def test_a_lockstep_rehearsal_shows_the_first_mode_growing_without_its_filter(tmp_path, free_udp_port, filtered):
    """flexible-flight through the two-process rig, judged from the recording alone: without a
    structural filter the bending as sensed grows and the run is flagged; with the shipped filter,
    it does not (the offline loop gives the same verdicts: tests/test_flex.py)."""
    out = tmp_path / "run.mcap"
    config = str(REPO / "autopilot" / "configs" / "pd-flexible-flight.toml") if filtered else None
    res = run_rehearsal(Rehearsal("flexible-flight", "mavlink", "lockstep", "pd", str(out), free_udp_port,
                                  quiet=True, autopilot_config=config))
    assert res["exit_status"] == {"plant": 0, "autopilot": 0}
    growth = run_results(read_recording(out))["bending_growth_per_s"]
    assert set(growth) == {"pitch", "yaw"}
    if filtered:
        assert all(r < 0.0 for r in growth.values()), growth
        assert not any("bending" in f for f in res["flags"])
    else:
        assert all(r > 0.6 for r in growth.values()), growth
        assert any("pitch bending as sensed grew" in f for f in res["flags"])
