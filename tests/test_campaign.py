"""Dispersion campaigns: the batch engine lane by lane against `hil simulate`, the draws, the
spec's errors, the engines, resume, retries, reruns; statistics against scipy."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy import stats

from autopilot.attitude import AutopilotConfig
from hil.campaign.report import spearman, wilson
from hil.campaign.spec import load_spec
from hil.cli import main as hil_main
from hil.offline.batch import simulate_batch
from hil.offline.simulate import simulate
from plant_server.scenario import ScenarioError, load_scenario
from rig_support.jit import ENV_JIT

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(300)

REALISM_SCENARIO = """
name = "batch-realism"
[coupling]
inertia = true
kinematic = true
earth_rotation = true
[command]
pitch_rad = 0.1
yaw_rad = 0.05
roll_rad = 0.03
[actuator]
swing_limit_rad = 0.1745
servo = "first_order"
servo_time_constant_s = 0.01
rate_limit_rad_s = 10.0
dead_band_rad = 0.0002
delay_periods = 1
[sensors]
seed = 3
gyro_noise_density_rad_s_per_rthz = 1e-4
gyro_bias_rad_s = 1e-4
gyro_bias_walk_rad_s_per_rts = 1e-5
rate_quantization_rad_s = 1e-5
attitude = "reference"
attitude_noise_rad = 1e-5
delay_periods = 1
[disturbance]
seed = 4
pitch_gust_amplitude_rad_s2 = 0.3
pitch_gust_start_s = 0.3
pitch_gust_duration_s = 0.2
yaw_turbulence_rms_rad_s2 = 0.05
[vehicle.schedule]
time_s = [30.0, 38.0, 46.0]
pitch_stiffness_per_s2 = [35.0, 40.91, 44.0]
pitch_control_per_s2 = [44.0, 48.35, 50.0]
start_time_s = 38.0
[run]
duration_s = 1.0
"""

REALISM_SPEC = """
name = "realism-dispersions"
scenario = "base.toml"
controllers = ["pd"]
runs = 200
seed = 11
batch_size = 64
[dispersions]
"vehicle.pitch_control_per_s2" = { normal = { mean_pct = 0, sd_pct = 10 } }
"vehicle.ix_over_ic" = { uniform = [0.0, 0.1] }
"command.yaw_rad" = { uniform = [-0.1, 0.1] }
"actuator.servo_time_constant_s" = { uniform = [0.002, 0.02] }
"actuator.rate_limit_rad_s" = { uniform = [5.0, 20.0] }
"sensors.seed" = { integers = [0, 1000] }
"sensors.gyro_noise_density_rad_s_per_rthz" = { uniform = [0.0, 3e-4] }
"disturbance.seed" = { integers = [0, 1000] }
"disturbance.pitch_gust_amplitude_rad_s2" = { uniform = [0.0, 1.0] }
"vehicle.schedule.start_time_s" = { uniform = [32.0, 44.0] }
"autopilot.pd.kp" = { normal = { mean_pct = 0, sd_pct = 5 } }
[requirements]
"pitch.overshoot" = { max = 0.35 }
"""

SMALL_SPEC = """
name = "small"
scenario = "small.toml"
controllers = ["pd", "fuzzy"]
runs = 40
seed = 5
batch_size = 8
[dispersions]
"vehicle.pitch_control_per_s2" = { normal = { mean_pct = 0, sd_pct = 10 } }
"command.yaw_rad" = { uniform = [-0.5, 0.5] }
"command.roll_rad" = { truncnormal = { mean = 0, sd = 0.3, low = -0.4, high = 0.4 } }
[requirements]
"pitch.overshoot" = { max = 0.35 }
"pitch.settling_time_s" = { max = 0.6 }
"""


@pytest.fixture
def realism_spec(tmp_path):
    (tmp_path / "base.toml").write_text(REALISM_SCENARIO)
    (tmp_path / "spec.toml").write_text(REALISM_SPEC)
    return load_spec(tmp_path / "spec.toml")


@pytest.fixture
def small(tmp_path):
    (tmp_path / "small.toml").write_text('[coupling]\ninertia = true\nkinematic = true\n[command]\nyaw_rad = 0.3\n'
                                         '[run]\nduration_s = 0.6\n')
    (tmp_path / "small-spec.toml").write_text(SMALL_SPEC)
    return tmp_path / "small-spec.toml"


def _lanes_against_scalar(spec, cases, controller):
    scenarios, configs = [], []
    for c in cases:
        s, cfg = spec.case(spec.draws(c), controller)
        scenarios.append(s)
        configs.append(cfg)
    run = simulate_batch(scenarios, configs, keep_trajectories=True)
    worst = 0.0
    for lane, (s, cfg) in enumerate(zip(scenarios, configs)):
        scalar = simulate(s, cfg)
        worst = max(worst, float(np.max(np.abs(run.angles[:, lane, :] - scalar.state[:, :3]))))
        for ch, m in scalar.metrics().items():
            for name, value in m.items():
                got = run.metrics[lane][f"{ch}.{name}"]
                assert (got is None) == (value is None) and (value is None or abs(got - value) <= 1e-9), (ch, name)
    return worst


def test_200_dispersed_cases_with_every_realism_feature_equal_hil_simulate_lane_by_lane(realism_spec):
    from hil.offline.batch import structure_of

    cases = list(range(200))
    shapes = {structure_of(realism_spec.case(realism_spec.draws(c), "pd")[0]) for c in cases}
    assert len(shapes) == 1  # one batch of 200 lanes, each with its own numbers and noise streams
    assert _lanes_against_scalar(realism_spec, cases, "pd") <= 1e-9


def _another_value(kind: str, base):
    """A valid value of a scenario key's kind other than its base value."""
    if kind == "bool":
        return not base
    if kind.startswith("int"):
        return (base or 0) + 1
    if kind == "lat":
        return 10.0
    if kind in ("pos", "nonneg", "any"):
        return 0.5 if not base else base * 1.1
    return None  # a choice of names (servo kind, attitude kind): structural anyway


@pytest.mark.parametrize("preset", ["paper-coupled", "realistic-flight"])
def test_a_campaign_dispersing_no_structural_key_keeps_its_base_structure(tmp_path, preset):
    """plan() builds no case when no dispersed key is structural: check that every other
    dispersible key leaves structure_of as the base has it."""
    from hil.campaign.spec import dispersible_keys
    from hil.offline.batch import is_structural, structure_of

    (tmp_path / "s.toml").write_text(f'scenario = "{preset}"\nruns = 1\n')
    spec = load_spec(tmp_path / "s.toml")
    flat = spec.base.to_dict()
    base_structure = structure_of(spec.base)
    checked = 0
    for key, kind in dispersible_keys().items():
        if is_structural(key) or key.startswith("autopilot."):
            continue
        section, _, name = key.partition(".")
        value = _another_value(kind, flat.get(section, {}).get(name))
        if value is None:
            continue
        try:
            scenario, _ = spec.case({key: value}, "pd")
        except ScenarioError:  # refused with this value (a jitter larger than its delay): a batch reports it
            continue
        assert structure_of(scenario) == base_structure, key
        checked += 1
    assert checked >= 40
    assert is_structural("run.rate_hz") and is_structural("sensors.seed") and not is_structural("command.yaw_rad")


def test_fuzzy_lanes_equal_hil_simulate_on_the_coupled_case(small):
    spec = load_spec(small, runs=60)
    assert _lanes_against_scalar(spec, list(range(60)), "fuzzy") <= 1e-9


def test_draws_are_reproducible_and_independent(tmp_path, small):
    spec = load_spec(small)
    assert spec.draws(7) == spec.draws(7) and spec.draws(7) != spec.draws(8)
    text = small.read_text()
    more = tmp_path / "more.toml"
    more.write_text(text.replace('[requirements]', '"vehicle.ix_over_ic" = { uniform = [0.0, 0.1] }\n[requirements]'))
    wider = load_spec(more, runs=5000)
    for case in (0, 3, 39):
        a, b = spec.draws(case), wider.draws(case)
        assert {k: a[k] for k in a} == {k: b[k] for k in a}  # a new parameter and more runs move nothing
    roll = [spec.draws(c)["command.roll_rad"] for c in range(40)]
    assert all(-0.4 <= r <= 0.4 for r in roll)


@pytest.mark.parametrize(("edit", "message"), [
    (('"command.yaw_rad"', '"command.yaw_deg"'), r"\[dispersions\] command.yaw_deg: not a dispersible key"),
    (("uniform = [-0.5, 0.5]", "uniform = [0.5, -0.5]"), r"command.yaw_rad: uniform needs low < high"),
    (("sd_pct = 10", "sd_pct = -10"), r"pitch_control_per_s2: a standard deviation cannot be negative"),
    (('"pitch.overshoot"', '"pitch.wobble"'), r"\[requirements\] pitch.wobble: unknown metric"),
    (("runs = 40", "runs = 0"), r"runs: expected an integer >= 1"),
    (("seed = 5", "seeds = 5"), r"seeds: unknown key"),
    (("mean = 0, sd = 0.3, low", "mean = 9, sd = 0.3, low"), r"so far outside"),
])
def test_a_bad_spec_is_one_line_naming_file_and_key_and_exit_2(tmp_path, small, capsys, edit, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(small.read_text().replace(*edit))
    assert hil_main(["campaign", "run", str(bad), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.toml" in err and len(err.splitlines()) == 1
    import re

    assert re.search(message, err), err
    assert not (tmp_path / "never").exists()  # nothing ran


def test_a_campaign_writes_cases_summary_and_report(tmp_path, small, capsys):
    out = tmp_path / "run"
    assert hil_main(["campaign", "run", str(small), "--out", str(out), "--workers", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    table = pq.read_table(out / "cases.parquet")
    assert table.num_rows == 80 and table["case"].to_pylist()[:4] == [0, 0, 1, 1]
    for column in ("case", "controller", "vehicle.pitch_control_per_s2", "command.yaw_rad", "pitch.sse",
                   "pitch.overshoot", "pitch.overshoot_rel_final", "pitch.settling_time_s", "swing.peak_rad",
                   "pitch.rate_limit_s", "failed", "error"):
        assert column in table.column_names, column
    fuzzy = summary["per_controller"]["fuzzy"]["requirements"]["pitch.overshoot"]
    assert fuzzy["cases"] == 40 and 0 <= fuzzy["pass_rate"] <= 1
    assert fuzzy["wilson95"][0] <= fuzzy["pass_rate"] <= fuzzy["wilson95"][1]
    assert summary["seed"] == 5 and "dispersions" in summary
    report = (out / "report.md").read_text()
    assert "Wilson" in report and "Spearman" in report and "Worst cases" in report
    assert list(out.glob("hist-*.png")) and (out / "scatter-strongest.png").exists()
    assert hil_main(["campaign", "show", str(out)]) == 0
    assert "pitch.overshoot" in capsys.readouterr().out
    # the exact rerun of one case, in the scalar simulator
    row = next(r for r in table.to_pylist() if r["case"] == 17 and r["controller"] == "fuzzy")
    assert hil_main(["campaign", "rerun", str(out), "17", "--controller", "fuzzy", "--json",
                     "--out", str(tmp_path / "case17.mcap")]) == 0
    again = json.loads(capsys.readouterr().out)["results"]["fuzzy"]["pitch"]
    for name in ("sse", "overshoot", "settling_time_s"):
        assert abs(again[name] - row[f"pitch.{name}"]) <= 1e-9
    assert hil_main(["review", str(tmp_path / "case17.mcap"), "--json"]) == 0
    capsys.readouterr()
    assert hil_main(["campaign", "scenario", str(out), "17"]) == 0
    toml = tmp_path / "case17.toml"
    toml.write_text(capsys.readouterr().out)
    tr = simulate(load_scenario(str(toml)), AutopilotConfig("fuzzy"))
    assert abs(tr.metrics()["pitch"]["overshoot"] - row["pitch.overshoot"]) <= 1e-9


def test_a_failing_batch_is_retried_and_reported(tmp_path, small, monkeypatch, capsys):
    from hil.campaign.engine import FAIL_ONCE_ENV

    monkeypatch.setenv(FAIL_ONCE_ENV, "pd-000-00001")
    out = tmp_path / "retry"
    assert hil_main(["campaign", "run", str(small), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["retried_batches"] == ["pd-000-00001"] and summary["failed_batches"] == {}
    assert pq.read_table(out / "cases.parquet").num_rows == 80


def test_a_worker_that_dies_fails_its_batches_and_resume_flies_them(tmp_path, small, monkeypatch, capsys):
    import multiprocessing

    from hil.campaign import engine

    if multiprocessing.get_start_method() != "fork":
        pytest.skip("the workers must inherit the patched _fly (fork)")
    died = tmp_path / "died"
    fly = engine._fly

    def dying(spec, batch, built, marker):
        if batch.id == "pd-000-00001" and not died.exists():
            died.write_text("")
            os._exit(9)  # as a worker killed by the OOM killer would
        return fly(spec, batch, built, marker)

    monkeypatch.setattr(engine, "_fly", dying)
    out = tmp_path / "died-run"
    assert hil_main(["campaign", "run", str(small), "--out", str(out), "--json"]) == 1
    failed = json.loads(capsys.readouterr().out)["failed_batches"]
    assert "pd-000-00001" in failed and "BrokenProcessPool" in failed["pd-000-00001"]
    assert hil_main(["campaign", "resume", str(out), "--json"]) == 0
    assert pq.read_table(out / "cases.parquet").num_rows == 80


def test_an_interrupted_campaign_resumes_with_only_what_is_missing(tmp_path, small, capsys):
    full = tmp_path / "full"
    assert hil_main(["campaign", "run", str(small), "--out", str(full), "--json"]) == 0
    capsys.readouterr()
    out = tmp_path / "cut"
    from hil.campaign.engine import PAUSE_ENV

    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "campaign", "run", str(small), "--out", str(out),
                             "--workers", "1", "--json"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, PAUSE_ENV: "0.5", ENV_JIT: "1"})  # compiled, as `full`: bit for bit
    deadline = time.monotonic() + 120
    while not list((out / "batches").glob("*.parquet")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)  # readiness: the first finished batch on disk
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    done = {p.name for p in (out / "batches").glob("*.parquet")}
    total = len(json.loads((out / "campaign.json").read_text())["batches"])
    if proc.returncode == 0:
        pytest.skip("the campaign finished before the interrupt landed")
    assert proc.returncode == 130 and b"resume" in err and 0 < len(done) < total
    assert hil_main(["campaign", "resume", str(out), "--json"]) == 0
    assert f"{total - len(done)} of {total} batches to run" in capsys.readouterr().err
    assert {p.name for p in (out / "batches").glob("*.parquet")} >= done
    assert pq.read_table(out / "cases.parquet").equals(pq.read_table(full / "cases.parquet"))


def test_the_ray_engine_equals_the_local_engine_bit_for_bit(tmp_path, small, capsys, monkeypatch):
    ray = pytest.importorskip("ray", reason="Ray is the [cluster] extra; make test installs it")
    monkeypatch.setenv(ENV_JIT, "1")  # Ray's workers compiled, as this process (bit for bit)
    local, remote = tmp_path / "local", tmp_path / "ray"
    assert hil_main(["campaign", "run", str(small), "--out", str(local), "--json"]) == 0
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        assert hil_main(["campaign", "run", str(small), "--out", str(remote), "--engine", "ray", "--json"]) == 0
    finally:
        ray.shutdown()
    capsys.readouterr()
    assert pq.read_table(remote / "cases.parquet").equals(pq.read_table(local / "cases.parquet"))


def test_a_failing_batch_is_retried_by_ray_and_reported(tmp_path, small, monkeypatch, capsys):
    ray = pytest.importorskip("ray", reason="Ray is the [cluster] extra; make test installs it")
    from hil.campaign.engine import FAIL_ONCE_ENV

    monkeypatch.setenv(FAIL_ONCE_ENV, "fuzzy-000-00002")
    out = tmp_path / "ray-retry"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        assert hil_main(["campaign", "run", str(small), "--out", str(out), "--engine", "ray", "--json"]) == 0
    finally:
        ray.shutdown()
    summary = json.loads(capsys.readouterr().out)
    assert summary["retried_batches"] == ["fuzzy-000-00002"] and summary["failed_batches"] == {}
    assert pq.read_table(out / "cases.parquet").num_rows == 80


def test_wilson_interval_and_spearman_against_scipy():
    for passes, n in ((0, 10), (7, 10), (95, 100), (100, 100), (1234, 5000)):
        ref = stats.binomtest(passes, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson(passes, n) == pytest.approx((ref.low, ref.high), abs=1e-12)
    rng = np.random.default_rng(1)
    x = rng.normal(size=300)
    y = np.round(x + rng.normal(size=300), 1)  # with ties
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, abs=1e-12)


def test_the_worst_cases_re_flown_through_the_rig_agree_with_offline(tmp_path, small, capsys):
    out = tmp_path / "hil"
    assert hil_main(["campaign", "run", str(small), "--runs", "10", "--out", str(out), "--hil-worst", "1"]) == 0
    rows = json.loads((out / "hil-worst.json").read_text())
    assert rows and all(r["agree"] is not False and r["exit_status"]["plant"] == 0 for r in rows)
    assert {r["controller"] for r in rows} == {"pd", "fuzzy"}
    assert any(r["metric"] == "pitch.overshoot" and r["wire"] is not None for r in rows)
    assert "versions" in json.loads((out / "summary.json").read_text())


def test_margins_are_campaign_metrics_and_requirements(tmp_path, small, capsys):
    """A margin requirement makes every case compute its margins; each equals hil margins of
    the case's own scenario, and a resume keeps computing them."""
    from hil.margins.analysis import analyse

    spec_text = small.read_text().replace('runs = 40', 'runs = 6').replace(
        '[requirements]', '[requirements]\n"pitch.pm_deg" = { min = 30 }')
    (tmp_path / "margins-spec.toml").write_text(spec_text)
    out = tmp_path / "margins"
    assert hil_main(["campaign", "run", str(tmp_path / "margins-spec.toml"), "--out", str(out), "--json"]) in (0, 1)
    summary = json.loads(capsys.readouterr().out)
    table = pq.read_table(out / "cases.parquet").to_pylist()
    for column in ("pitch.gm_db", "pitch.pm_deg", "pitch.dm_ms", "roll.dm_ms"):
        assert column in table[0], column
    assert "pitch.pm_deg" in summary["per_controller"]["pd"]["requirements"]
    assert "pitch.dm_ms" in summary["per_controller"]["fuzzy"]["metrics"]
    spec = load_spec(tmp_path / "margins-spec.toml")
    for row in table[:4]:
        s, cfg = spec.case(spec.draws(row["case"]), row["controller"])
        ref = next(r for r in analyse(s, cfg) if r["channel"] == "pitch")
        assert row["pitch.pm_deg"] == pytest.approx(ref["pm_deg"], abs=0.05)
        assert row["pitch.dm_ms"] == pytest.approx(ref["dm_ms"], rel=2e-3)
    # --margins asks for them without a requirement, and the manifest remembers it
    out2 = tmp_path / "flag"
    assert hil_main(["campaign", "run", str(small), "--runs", "2", "--margins", "--out", str(out2), "--json"]) in (0, 1)
    capsys.readouterr()
    from hil.campaign.engine import load_manifest

    assert load_manifest(out2)[0].margins
    assert "yaw.gm_db" in pq.read_table(out2 / "cases.parquet").column_names


def test_a_campaign_over_the_structure_flies_its_filters_and_disperses_one_mode_entry(tmp_path):
    """campaigns/flexible-dispersions.toml: a mode list's entries dispersed by index, the
    [autopilot] filters flown in every case, lanes equal to `hil simulate` with the bending's
    growth, and the unfiltered twin's cases equal to it but for the filter."""
    spec = load_spec(REPO / "campaigns" / "flexible-dispersions.toml", runs=12)
    bare = load_spec(REPO / "campaigns" / "flexible-dispersions-unfiltered.toml", runs=12)
    assert "pitch.bending_growth_per_s" in spec.metrics and "pitch.bending_growth_per_s" in spec.requirements
    for c in range(3):
        values = spec.draws(c)
        assert values == bare.draws(c)  # the same cases
        scenario, config = spec.case(values, "pd")
        first = next(m for m in scenario.structure.bending if m.channel == "pitch")
        second = [m for m in scenario.structure.bending if m.channel == "pitch"][1]
        assert first.frequency_rad_s == values["vehicle.bending.pitch.frequency_rad_s[0]"]
        assert 126.0 <= first.frequency_rad_s <= 154.0
        assert first.slope_at_sensor == values["vehicle.bending.pitch.slope_at_sensor[0]"]
        assert second.frequency_rad_s == values["vehicle.bending.pitch.frequency_rad_s[1]"]
        assert [s.kind for s in config.filters.pitch] == ["lead_lag", "notch"]
        assert not bare.case(values, "pd")[1].filters.active
    assert spec.base.structure.bending[0].frequency_rad_s == 140.0  # the base scenario is untouched
    cases = list(range(12))
    assert _lanes_against_scalar(spec, cases, "pd") <= 1e-9
    scenarios, configs = zip(*(spec.case(spec.draws(c), "pd") for c in cases))
    run = simulate_batch(list(scenarios), list(configs))
    for lane, (s, cfg) in enumerate(zip(scenarios, configs)):
        growth = simulate(s, cfg).structure_growth(s.rate_hz, ("pitch", "yaw"))
        for ch, rate in growth.items():
            assert abs(run.metrics[lane][f"{ch}.bending_growth_per_s"] - rate) <= 1e-9


@pytest.mark.parametrize(("line", "message"), [
    ('"vehicle.bending.pitch.frequency_rad_s[5]" = { uniform = [1.0, 2.0] }', "no such mode entry"),
    ('"vehicle.bending.roll.frequency_rad_s[0]" = { uniform = [1.0, 2.0] }', "not a dispersible key"),
])
def test_a_bad_mode_entry_is_one_line(tmp_path, capsys, line, message):
    (tmp_path / "s.toml").write_text(f'scenario = "flexible-flight"\nruns = 2\n[dispersions]\n{line}\n')
    assert hil_main(["campaign", "run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_percentage_dispersions_of_the_gains_centre_on_the_campaigns_own(tmp_path):
    (tmp_path / "s.toml").write_text('scenario = "paper-nominal"\nruns = 400\ncontrollers = ["pd"]\n'
                                     '[autopilot.pd]\nkp = 10.0\n'
                                     '[dispersions]\n"autopilot.pd.kp" = { normal = { mean_pct = 0, sd_pct = 1 } }\n')
    spec = load_spec(tmp_path / "s.toml")
    kps = [spec.case(spec.draws(c), "pd")[1].pd_gains.kp for c in range(400)]
    assert abs(np.mean(kps) - 10.0) < 0.05 and 0.05 < np.std(kps) < 0.15  # about 10 +/- 1 %, not 5.84's
