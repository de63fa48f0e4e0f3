"""Scenario loading and the `hil simulate` / `hil reproduce` command lines."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import main as hil_main
from hil.studies.reproduce import PAPER_TABLE_II, pd_closed_form_sse
from plant_server.scenario import ScenarioError, load_scenario, preset_names

REPO = Path(__file__).resolve().parents[1]


def test_presets_load_with_expected_settings():
    assert {"paper-nominal", "paper-coupled", "realistic-gimbal"} <= set(preset_names())
    nominal, coupled = load_scenario("paper-nominal"), load_scenario("paper-coupled")
    assert not (nominal.coupling.inertia or nominal.coupling.kinematic)
    assert coupled.coupling.inertia and coupled.coupling.kinematic and coupled.coupling.earth_rotation
    assert coupled.coupling.launch_latitude_rad == pytest.approx(math.radians(32.0))
    assert coupled.command.yaw_rad != 0.0 and coupled.command.roll_rad != 0.0
    assert nominal.steps == 3000 and nominal.swing_limit_rad == 400.0


def test_partial_file_takes_defaults(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('[run]\nrate_hz = 250\n[coupling]\nlaunch_azimuth_deg = 45\n')
    s = load_scenario(str(path))
    assert s.rate_hz == 250.0 and s.duration_s == 3.0 and s.command.pitch_rad == 1.0
    assert s.coupling.launch_azimuth_rad == pytest.approx(math.pi / 4)
    assert s.name == "mine"


BAD_FILES = [
    ("[run]\nrate_hz = 100\nspeed = 3\n", r"\[run\] speed: unknown key"),
    ("[wings]\nspan = 3\n", r"wings: unknown key"),
    ('[run]\nrate_hz = "fast"\n', r"\[run\] rate_hz: expected a number"),
    ("[coupling]\ninertia = 1\n", r"\[coupling\] inertia: expected true or false"),
    ("[command]\npitch_rad = nan\n", r"\[command\] pitch_rad: must be finite"),
    ("[actuator]\nswing_limit_rad = inf\n", r"\[actuator\] swing_limit_rad: must be finite"),
    ("[run]\nduration_s = -1.0\n", r"\[run\] duration_s: must be positive"),
    ("[vehicle]\nix_over_ic = -0.1\n", r"\[vehicle\] ix_over_ic: must not be negative"),
    ("[run]\nphysics_substeps = 1.5\n", r"\[run\] physics_substeps: expected an integer"),
    ("[coupling]\nlaunch_latitude_deg = 91\n", r"launch_latitude_deg: latitude must be within"),
    ("[run\nrate_hz = 1\n", r"not valid TOML"),
    ("run = 3\n", r"run: expected a \[run\] table"),
]


@pytest.mark.parametrize(("text", "message"), BAD_FILES)
def test_bad_scenario_gives_one_line_and_exit_2(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(str(path))
    assert hil_main(["simulate", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and re.search(message, err)


def test_missing_file_and_unknown_preset(capsys):
    assert hil_main(["simulate", "--scenario", "/nonexistent/x.toml"]) == 2
    assert "/nonexistent/x.toml: no such scenario file" in capsys.readouterr().err
    assert hil_main(["simulate", "--scenario", "no-such-preset"]) == 2
    assert "no such preset scenario" in capsys.readouterr().err


def test_bad_scenario_in_a_real_process_has_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[run]\nrate_hz = -5\n")
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "simulate", "--scenario", str(path)],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "[run] rate_hz: must be positive" in proc.stderr


def test_simulate_json_shape(capsys, tmp_path):
    plot = tmp_path / "p.png"
    assert hil_main(["simulate", "--scenario", "paper-coupled", "--json", "--plot", str(plot)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["scenario"] == "paper-coupled"
    assert set(doc["results"]) == {"pd", "fuzzy"}
    keys = {"sse", "overshoot", "overshoot_rel_final", "rise_time_s", "settling_time_s", "peak_time_s"}
    for controller in doc["results"].values():
        assert set(controller) == {"pitch", "yaw", "roll"}
        for metrics in controller.values():
            assert set(metrics) == keys
    assert doc["results"]["pd"]["pitch"]["sse"] == pytest.approx(pd_closed_form_sse(), abs=1e-6)
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_simulate_json_null_for_zero_command(capsys):
    assert hil_main(["simulate", "--controller", "pd", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["results"]) == {"pd"}
    assert all(v is None for v in doc["results"]["pd"]["yaw"].values())


def test_reproduce_writes_table_figure_and_doc_matches(tmp_path, capsys):
    assert hil_main(["reproduce", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "reproduction.json").read_text())
    assert (tmp_path / "fig-9-10.png").read_bytes()[:4] == b"\x89PNG"
    table = data["table_ii"]
    assert set(table) == {"pd/nominal", "pd/coupled", "fuzzy/nominal", "fuzzy/coupled"}
    for key, cell in table.items():
        design, case = key.split("/")
        assert cell["paper"] == PAPER_TABLE_II[(design, case)]
    # The paper's qualitative result holds: coupling hurts the classical PD more.
    pd_growth = table["pd/coupled"]["project"]["overshoot"] - table["pd/nominal"]["project"]["overshoot"]
    fz_growth = table["fuzzy/coupled"]["project"]["overshoot"] - table["fuzzy/nominal"]["project"]["overshoot"]
    assert pd_growth > 5 * abs(fz_growth) and pd_growth > 0.05
    # The committed document quotes the numbers this code produces.
    doc = (REPO / "docs" / "paper-reproduction.md").read_text()
    for cell in table.values():
        assert f"{cell['project']['sse']:.4f}" in doc
        assert f"{cell['project']['overshoot']:.4f}" in doc
