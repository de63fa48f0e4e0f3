"""The two-process rehearsal over a real SocketCAN vcan0.

These run where vcan0 exists: natively, or inside the VM of tools/vcan-vm (`make test-vcan`,
which README's `make test` runs). Elsewhere they skip with the reason. Under the VM's
software emulation Python runs ~50x slower, so timings here are never performance figures.
"""

from __future__ import annotations

import json
import select
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cantools
import numpy as np
import pytest

from autopilot.attitude import AutopilotConfig
from hil.offline.simulate import simulate
from hil.rig.processes import wait_until_ready
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.recording import read_recording
from plant_server.scenario import load_scenario
from protocols.can_link import vcan0_available

REPO = Path(__file__).resolve().parents[2]


pytestmark = [
    pytest.mark.skipif(not vcan0_available(), reason="no SocketCAN vcan0 here: `make test-vcan` runs these in a VM"),
    pytest.mark.timeout(900),
]
# DBC quantisation (docs/wire-contract.md): step metrics of CAN and MAVLink runs agree to
# a few 1e-3 of the 1 rad command; measured agreement is reported by the assertion message.
METRIC_TOLERANCE = 5e-3


# Under emulation an autopilot can take longer than the default 30 s to import and say hello.
EMULATED_WAIT = ("--wait-s", "120")


def _can(tmp_path, name, plant_args=(), **kw):
    return run_rehearsal(Rehearsal(transport="can", can_interface="socketcan", can_channel="vcan0",
                                   out=str(tmp_path / f"{name}.mcap"), quiet=True,
                                   plant_args=EMULATED_WAIT + tuple(plant_args), **kw))


@pytest.mark.parametrize("scenario", ["paper-coupled"])  # the coupled case exercises every channel
def test_can_lockstep_metrics_match_the_offline_loop(tmp_path, scenario):
    """CAN against the offline loop; MAVLink lockstep against the offline loop is tested
    natively (tests/test_rehearsal.py), so CAN within the DBC's quantisation of it is CAN within
    that of MAVLink, without a second rig run in the slow VM."""
    # 1 s of the 3 s scenarios: the step response is settled by then, and the VM is slow.
    can_res = _can(tmp_path, "can", scenario=scenario, mode="lockstep", controller="pd", duration_s=1.0)
    assert can_res["exit_status"]["plant"] == 0
    assert can_res["loop"]["rejected"] == {} and can_res["loop"]["states_answered"] == 1001
    offline = simulate(replace(load_scenario(scenario), duration_s=1.0), AutopilotConfig("pd")).metrics()
    for channel, metrics in offline.items():
        for name, value in metrics.items():
            other = can_res["results"]["pd"][channel][name]
            if value is None:
                assert other is None
            else:
                assert abs(other - value) <= METRIC_TOLERANCE, (channel, name, other, value)


def _start_logger(tmp_path):
    summary = tmp_path / "logger.json"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "record", "--can-interface", "socketcan",
                             "--can-channel", "vcan0", "--out", str(tmp_path / "bus.mcap"),
                             "--summary-json", str(summary)], cwd=REPO, stderr=subprocess.PIPE, text=True)
    assert "logging" in proc.stderr.readline()
    return proc, summary


PROBE_ID = 0x7A0  # outside the DBC: tells a candump that it is listening, then filtered out


def _wait_listening(read_lines, timeout_s: float = 60.0) -> None:
    """Send probe frames until candump has printed one (its readiness signal), within a timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        subprocess.run(["cansend", "vcan0", f"{PROBE_ID:03X}#00"], check=True, timeout=30)
        if any(ident == PROBE_ID for ident, _ in _parse_candump(read_lines(0.2))):
            return
    raise AssertionError(f"candump did not start listening within {timeout_s} s")


def _parse_candump(text: str) -> list[tuple[int, bytes]]:
    frames = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 3 and "#" in parts[2]:
            ident, data = parts[2].split("#", 1)
            frames.append((int(ident, 16), bytes.fromhex(data)))
    return frames


@pytest.mark.skipif(shutil.which("candump") is None, reason="needs can-utils (candump, cansend)")
def test_the_bus_logger_and_candump_see_every_frame_and_cantools_decodes_them(tmp_path):
    """One run, two independent listeners: the rig's bus logger (hil record) and can-utils'
    candump, whose log cantools decodes with the project's DBC. The run is realistic-gimbal,
    which drives the swing to its 0.1745 rad stop: nothing may be rejected out_of_range (the
    DBC's rounding once made every full deflection 0.1748 rad). One rig run for both checks:
    each costs the emulated CPU half a minute of start-up."""
    log = tmp_path / "candump.log"

    def dumped() -> list[tuple[int, bytes]]:
        return [f for f in _parse_candump(log.read_text()) if f[0] != PROBE_ID]

    logger = None
    with log.open("w") as fh:  # -d: candump reports frames the kernel dropped for it
        dump = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", "-d", "vcan0"], stdout=fh, text=True)
        try:
            _wait_listening(lambda wait_s: (time.sleep(wait_s), log.read_text())[1])
            logger, summary = _start_logger(tmp_path)  # after the probes: it must see the run's frames only
            res = _can(tmp_path, "run", scenario="realistic-gimbal", mode="lockstep", controller="pd",
                       duration_s=0.5)
            sent = res["plant"]["link"]["tx_units"] + res["autopilot"]["link"]["tx_units"]
            deadline = time.monotonic() + 60
            while len(dumped()) < sent and time.monotonic() < deadline:
                time.sleep(0.1)  # candump writes what it has read; bounded by the deadline
        finally:
            dump.send_signal(signal.SIGINT)
            dump.wait(60)
            if logger is not None:  # on SIGINT the logger drains its socket before it finishes the file
                logger.send_signal(signal.SIGINT)
                logger.wait(120)
    # Saturating commands: accepted, and counted as clipped at both ends.
    assert res["exit_status"] == {"plant": 0, "autopilot": 0}, res.get("warnings")
    assert res["plant"]["link"]["rejected"] == {} and res["plant"]["failsafe_steps"] == 0
    assert res["plant"]["clipped_commands"] > 0 and res["autopilot"]["clipped"] > 0
    # The bus logger and candump saw every frame both nodes sent.
    assert json.loads(summary.read_text())["frames"] == sent
    run = read_recording(tmp_path / "bus.mcap")
    assert run.complete and run.topics["/raw/rx"] == sent
    frames = dumped()
    db = cantools.database.load_file(str(REPO / "protocols" / "hil.dbc"), strict=True)
    decoded = [db.decode_message(ident, data) for ident, data in frames]  # raises on anything foreign
    assert len(decoded) == sent
    # Read by cantools alone, the pitch angle of every state is the one the plant recorded.
    thetas = np.array([d["Theta"] for (ident, _), d in zip(frames, decoded) if ident == 0x100])
    recorded = read_recording(res["recording"]).states["theta_rad"]
    resolution = db.get_message_by_frame_id(0x100).get_signal_by_name("Theta").scale
    assert thetas.size == recorded.size == 501
    assert np.abs(thetas - recorded).max() <= resolution, np.abs(thetas - recorded).max()


@pytest.mark.skipif(shutil.which("cansend") is None, reason="needs can-utils (candump, cansend)")
def test_injected_bad_frames_are_rejected_counted_and_recorded(tmp_path, free_run_seconds=1.0):
    rec = tmp_path / "run.mcap"
    summary = tmp_path / "plant.json"
    ready = tmp_path / "ready"
    plant = subprocess.Popen([sys.executable, "-m", "plant_server.cli", "--transport", "can", "--can-interface",
                              "socketcan", "--can-channel", "vcan0", "--mode", "lockstep", "--duration-s",
                              str(free_run_seconds), "--record", str(rec), "--summary-json", str(summary),
                              # An emulated autopilot under load took more than the default 30 s.
                              "--ready-file", str(ready), "--quiet", "--wait-s", "120"], cwd=REPO)
    assert wait_until_ready(plant, ready, 60), "plant-server did not come up"
    # Catch the autopilot's first counters frame (0x1E1) as it goes by, to replay it.
    catch = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", f"vcan0,1E1:7FF,{PROBE_ID:03X}:7FF"],
                             stdout=subprocess.PIPE, text=True)

    def lines(wait_s: float) -> str:
        ready_now, _, _ = select.select([catch.stdout], [], [], wait_s)
        return catch.stdout.readline() if ready_now else ""

    _wait_listening(lines)
    ap = subprocess.Popen([sys.executable, "-m", "autopilot.cli", "--transport", "can", "--can-interface",
                           "socketcan", "--can-channel", "vcan0", "--quiet"], cwd=REPO)
    try:
        deadline = time.monotonic() + 120
        caught: list[tuple[int, bytes]] = []
        while not caught and time.monotonic() < deadline:
            caught = [f for f in _parse_candump(lines(1.0)) if f[0] == 0x1E1]
        catch.kill()
        catch.wait(30)
        [(ident, data)] = caught[:1]
        frame = data.hex().upper()
        flipped = bytearray(data)
        flipped[7] ^= 0x10
        for spec in (f"{ident:03X}#{frame}",  # replay: the same alive counter again
                     f"{ident:03X}#{flipped.hex().upper()}",  # a corrupted bit: bad CRC
                     "555#0011223344556677",  # an id the DBC does not have
                     f"{ident:03X}#0102"):  # the right id with the wrong length
            subprocess.run(["cansend", "vcan0", spec], check=True, timeout=30)
        assert plant.wait(600) == 0
    finally:
        for p in (plant, ap):
            if p.poll() is None:
                p.kill()
        ap.wait(60)
    rejected = json.loads(summary.read_text())["link"]["rejected"]
    # The replay is "repeated" if it beat the autopilot's next counters frame, "stale" if not.
    replay = {"repeated_counter", "stale_counter"} & set(rejected)
    assert replay and rejected[replay.pop()] >= 1, rejected
    for reason in ("bad_crc", "unknown_id", "wrong_length"):
        assert rejected.get(reason, 0) >= 1, (reason, rejected)
    run = read_recording(rec)
    recorded = {e.get("reason") for e in run.events if e["kind"] == "rejected"}
    assert {"bad_crc", "unknown_id", "wrong_length"} <= recorded and recorded & {"repeated_counter", "stale_counter"}
    assert len(run.states["seq"]) == int(free_run_seconds * 1000) + 1  # the run completed


def test_realtime_run_over_vcan_completes(tmp_path):
    """Realtime under emulation: only completion is checked; its timings are not figures. The
    emulated CPU's timing may leave a share of the run in failsafe (an autopilot slow to start)
    or the recorder behind: the plant rightly warns and exits 4 for those, and only for those.

    20 Hz, with a watchdog of a second (as the two-host tests): the emulated CPU steps the
    interpreted plant in some 12 ms, so at 50 Hz the two processes on one emulated CPU fell behind
    their clock, answers came 170-670 ms late (beside tools/cpu-hog), and a fresh-clone CI run
    flew every step in failsafe."""
    res = _can(tmp_path, "rt", plant_args=("--stale-after-periods", "20"), scenario="paper-nominal",
               mode="realtime", controller="pd", duration_s=5.0, rate_hz=20.0)
    assert res["plant"]["outcome"] == "completed" and res["plant"]["steps"] == 100
    assert res["loop"]["states_answered"] > 0  # the loop closed over the bus
    warnings = res["plant"].get("warnings", [])
    timing_only = all("flown in failsafe" in w or "recorder fell behind" in w for w in warnings)
    assert res["exit_status"]["plant"] == (4 if warnings else 0) and timing_only, warnings


def python_answers_over_can(run) -> dict[int, tuple[float, ...]]:
    """What the Python autopilot commands for the recorded states, as the plant would decode them:
    each state through the plant's CAN encoder and the autopilot's decoder, the law, the clip to the
    float32 full scale, the autopilot's CAN encoder and the plant's decoder again (in process)."""
    from autopilot.attitude import AttitudeAutopilot
    from protocols.can_codec import CanCodec
    from protocols.messages import Node, SwingCommand, VehicleState

    rate = float(run.run["rate_hz"])
    fs = float(np.float32(run.scenario["actuator"]["swing_limit_rad"]))
    codecs = {role: CanCodec(role) for role in (Node.PLANT, Node.AUTOPILOT)}
    for c in codecs.values():
        c.rate_hz, c.swing_full_scale_rad = rate, fs
    law = AttitudeAutopilot(AutopilotConfig(run.run.get("label.controller", "pd")), rate)
    reference = tuple(float(v) for v in run.guidance)
    out, previous_us = {}, None
    s = run.states
    for i in np.argsort(s["seq"], kind="stable"):
        sent = VehicleState(int(s["seq"][i]), int(s["sim_time_us"][i]), float(s["phi_rad"][i]), float(s["psi_rad"][i]),
                            float(s["theta_rad"][i]), float(s["w_x_rad_s"][i]), float(s["w_y_rad_s"][i]),
                            float(s["w_z_rad_s"][i]))
        got = next(m for f in codecs[Node.PLANT].encode(sent) for m in codecs[Node.AUTOPILOT].decode(f)
               if isinstance(m, VehicleState))
        dt = 1.0 / rate if previous_us is None else (got.sim_time_us - previous_us) * 1e-6
        previous_us = got.sim_time_us
        deltas = [max(-fs, min(fs, d)) for d in law(reference, got.angles_rad, dt)]
        command = SwingCommand(got.seq, got.sim_time_us, *deltas)
        back = next(m for f in codecs[Node.AUTOPILOT].encode(command) for m in codecs[Node.PLANT].decode(f)
                if isinstance(m, SwingCommand))
        out[sent.seq] = back.deltas_rad
    return out


def test_the_c_build_commands_over_can_what_the_python_autopilot_commands(tmp_path, c_autopilot):
    """The C reference build over SocketCAN (its frames packed by cantools' generated C, its CRC
    and alive counters its own) in lockstep on vcan0: every command equals what the Python autopilot
    commands for the same states through the same CAN codec (computed in process: a second
    rehearsal costs a minute of the emulated VM)."""
    res = _can(tmp_path, "c", scenario="paper-coupled", mode="lockstep", controller="pd", duration_s=0.5,
               autopilot_command=f"{c_autopilot} --controller pd --quiet")
    assert res["exit_status"]["plant"] == 0, res
    run = read_recording(tmp_path / "c.mcap")
    assert run.countdown is None and len(run.commands["state_seq"]) == 501
    expected = python_answers_over_can(run)
    c = run.commands
    for i, seq in enumerate(c["state_seq"].tolist()):
        got = (c["delta_theta_rad"][i], c["delta_psi_rad"][i], c["delta_phi_rad"][i])
        assert got == expected[seq], (seq, got, expected[seq])


@pytest.mark.parametrize("kind", ["c"])
def test_conformance_over_can(c_autopilot, kind):
    """`hil conformance --transport can`: the C build passes every clause (but for the timing figure,
    which the emulated VM can move). (The Python autopilot passes them too, and one that gives up when
    the plant restarts fails that clause, `quits-on-restart` below: docs/wire-contract.md; left out
    of the suite for the minute each costs in the emulated VM.)"""
    broken = Path(__file__).parents[1] / "data" / "broken_autopilot.py"
    command = {"c": f"{c_autopilot} --quiet", "python": f"{sys.executable} -m autopilot.cli --quiet",
               "quits-on-restart": f"{sys.executable} {broken} quits-on-restart --quiet"}[kind]
    p = subprocess.run([sys.executable, "-m", "hil.cli", "conformance", "--autopilot", command, "--transport", "can",
                        "--can-interface", "socketcan", "--can-channel", "vcan0", "--lockstep-states", "100",
                        "--json"], capture_output=True, text=True, timeout=600)
    assert p.returncode in (0, 1), p.stderr
    doc = json.loads(p.stdout)
    assert len(doc["clauses"]) == 8
    failed = [c["clause"] for c in doc["clauses"] if not c["passed"]]
    if kind == "quits-on-restart":
        assert "follows a plant restart" in failed, doc
    else:
        assert all(name.startswith("answers every state once") for name in failed), doc
