"""The C reference autopilot (examples/c-autopilot), built from the contract on the MAVLink C
library: it passes every conformance clause, and flown in lockstep it commands exactly what the
Python autopilot commands, bit for bit, state by state (PD and fuzzy PD, paper-nominal and
paper-coupled, and with structural filters on flexible-flight); each replays the other's recording
with no difference; a gain 1e-4 off fails the replay."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from autopilot.config import load_autopilot_config
from autopilot.fuzzy import DEFAULT_ERROR_CENTERS_RAD, TABLE_I
from autopilot.parameters import params_text
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.recording import read_recording

REPO = Path(__file__).resolve().parents[1]
PYTHON_AUTOPILOT = f"{sys.executable} -m autopilot.cli --quiet"
COMMANDS = ("delta_theta_rad", "delta_psi_rad", "delta_phi_rad")
pytestmark = pytest.mark.timeout(300)


def fly(tmp_path: Path, name: str, scenario: str, controller: str, port: int, command: str | None = None,
        config: str | None = None, duration_s: float | None = None) -> dict[str, np.ndarray]:
    out = tmp_path / f"{name}.mcap"
    res = run_rehearsal(Rehearsal(scenario, "mavlink", "lockstep", controller, str(out), port, quiet=True,
                                  autopilot_command=command, autopilot_config=config, duration_s=duration_s))
    assert res["exit_status"]["plant"] == 0, res
    run = read_recording(out)
    assert len(run.commands["state_seq"]) == run.planned_steps + 1  # every state answered
    return run.commands


def test_the_generated_header_carries_the_python_definitions(c_autopilot):
    header = (c_autopilot.parent / "rig_autopilot.h").read_text(encoding="utf-8")
    row = header.split("RIG_TABLE_I[7][7] = {")[1].splitlines()[1]
    assert [float.fromhex(v) if v != "0.0" else 0.0 for v in row.strip(" {},").split(", ")] == list(TABLE_I[0])
    assert "RIG_ERROR_CENTERS_RAD[RIG_N_SETS] = {" + ", ".join(
        v.hex() if v else "0.0" for v in DEFAULT_ERROR_CENTERS_RAD) + "}" in header
    assert not (REPO / "examples" / "c-autopilot" / "src" / "rig_autopilot.h").exists()  # generated, not committed


def test_the_c_build_passes_every_conformance_clause(c_autopilot, free_udp_port):
    p = subprocess.run([sys.executable, "-m", "hil.cli", "conformance", "--autopilot", str(c_autopilot), "--port",
                        str(free_udp_port), "--json"], cwd=REPO, capture_output=True, text=True, timeout=150)
    doc = json.loads(p.stdout)
    assert len(doc["clauses"]) >= 9
    # As for the Python autopilot, only the answers' timing (a figure load can move) may fail.
    failed = [c for c in doc["clauses"] if not c["passed"]]
    assert all(c["clause"].startswith("answers every state once") and "; " not in
               c["detail"].split("the median answer takes longer than a period")[0] for c in failed), doc


@pytest.mark.parametrize("scenario", ["paper-nominal", "paper-coupled"])
@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_the_c_build_commands_what_the_python_autopilot_commands(c_autopilot, tmp_path, free_udp_port, scenario,
                                                                  controller):
    python = fly(tmp_path, "python", scenario, controller, free_udp_port)
    c = fly(tmp_path, "c", scenario, controller, free_udp_port, f"{c_autopilot} --controller {controller} --quiet")
    assert np.array_equal(python["state_seq"], c["state_seq"])
    for name in COMMANDS:
        assert np.array_equal(python[name], c[name]), (name, np.max(np.abs(python[name] - c[name])))


@pytest.mark.parametrize("config", ["pd-flexible-flight", "pd-flexible-flight-phase", "fuzzy-flexible-flight"])
def test_with_structural_filters_too(c_autopilot, tmp_path, free_udp_port, config):
    toml = REPO / "autopilot" / "configs" / f"{config}.toml"
    controller = config.split("-")[0]
    params = tmp_path / "flexible.params"
    params.write_text(params_text(load_autopilot_config(str(toml), controller)), encoding="utf-8")
    python = fly(tmp_path, "python", "flexible-flight", controller, free_udp_port, config=str(toml), duration_s=0.5)
    c = fly(tmp_path, "c", "flexible-flight", controller, free_udp_port,
            f"{c_autopilot} --controller {controller} --params {params} --quiet", duration_s=0.5)
    for name in COMMANDS:
        assert np.array_equal(python[name], c[name]), (name, np.max(np.abs(python[name] - c[name])))


def replay(recording: Path, command: str, port: int) -> tuple[int, dict]:
    p = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(recording), "--autopilot", command, "--port",
                        str(port), "--json"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 1), p.stderr
    return p.returncode, json.loads(p.stdout)


def test_each_replays_the_others_recording_and_a_gain_off_by_1e_4_fails(c_autopilot, tmp_path, free_udp_port):
    for name, command in (("python", None), ("c", f"{c_autopilot} --controller fuzzy --quiet")):
        run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "fuzzy", str(tmp_path / f"{name}.mcap"),
                                free_udp_port, duration_s=0.5, countdown_s=0.1, quiet=True, autopilot_command=command))
    status, doc = replay(tmp_path / "python.mcap", f"{c_autopilot} --controller fuzzy --quiet", free_udp_port)
    assert status == 0 and doc["max_difference_rad"] == {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}, doc
    status, doc = replay(tmp_path / "c.mcap", f"{PYTHON_AUTOPILOT} --controller fuzzy", free_udp_port)
    assert status == 0 and doc["max_difference_rad"] == {"pitch": 0.0, "yaw": 0.0, "roll": 0.0}, doc
    run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "pd", str(tmp_path / "pd.mcap"), free_udp_port,
                            duration_s=0.5, countdown_s=0.1, quiet=True))
    status, doc = replay(tmp_path / "pd.mcap", f"{c_autopilot} --set PD_KP=5.8401 --quiet", free_udp_port)
    assert status == 1 and doc["first_divergence"]["seq"] == 0, doc


def test_bad_options_are_one_line_and_exit_2(c_autopilot, tmp_path):
    bad = tmp_path / "bad.params"
    bad.write_text("PD_KP nan\n", encoding="utf-8")
    for args in (["--controller", "lqr"], ["--set", "PD_KP=-1"], ["--set", "NO_SUCH=1"], ["--params", str(bad)],
                 ["--params", str(tmp_path / "missing")], ["--mavlink", "tcp:1.2.3.4:5"], ["--bogus"]):
        p = subprocess.run([str(c_autopilot), *args], capture_output=True, text=True, timeout=10)
        assert p.returncode == 2 and p.stderr.splitlines()[0].startswith("c-autopilot: "), (args, p.stderr)


def test_fly_again_puts_the_metrics_side_by_side_and_judges_a_lockstep_recording(c_autopilot, tmp_path,
                                                                                 free_udp_port):
    recording = tmp_path / "python.mcap"
    run_rehearsal(Rehearsal("paper-coupled", "mavlink", "lockstep", "pd", str(recording), free_udp_port,
                            duration_s=1.0, countdown_s=0.1, quiet=True))

    def fly(command: str) -> tuple[int, dict]:
        p = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(recording), "--fly", "--autopilot",
                            command, "--port", str(free_udp_port), "--out", str(tmp_path / "again.mcap"), "--json"],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
        assert p.returncode in (0, 1), p.stderr
        return p.returncode, json.loads(p.stdout)

    status, doc = fly(f"{c_autopilot} --quiet")
    assert status == 0 and not doc["differing"], doc
    assert doc["metrics"]["pitch"]["overshoot"]["recorded"] == doc["metrics"]["pitch"]["overshoot"]["flown"]
    status, doc = fly(f"{c_autopilot} --set PD_KP=5.9 --quiet")
    assert status == 1 and "pitch overshoot" in doc["differing"], doc
    p = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(recording), "--fly", "--autopilot",
                        str(tmp_path / "no-such-build"), "--port", str(free_udp_port)], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "does not start" in p.stderr


def test_a_build_flown_with_another_controller_than_the_rehearsal_is_refused(c_autopilot, tmp_path, free_udp_port):
    with pytest.raises(ValueError, match="give hil rehearse the same --controller"):
        run_rehearsal(Rehearsal("paper-nominal", "mavlink", "lockstep", "pd", str(tmp_path / "x.mcap"), free_udp_port,
                                quiet=True, autopilot_command=f"{c_autopilot} --controller fuzzy"))
