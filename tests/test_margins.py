"""Stability margins against independent computations: python-control on loops built by hand,
brute-force closed-loop eigenvalues on the edge, quadrature of the describing function, the
plant's own piecewise integration for the fractional delay, and the nonlinear simulation."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import control
import numpy as np
import pytest
from scipy.integrate import quad

from autopilot.attitude import AutopilotConfig
from autopilot.fuzzy import TABLE_I, fuzzy_surface
from hil.margins import analysis as m
from plant_server.command_timing import CommandDelay, ModelledTiming, timed
from plant_server.scenario import load_scenario

pytestmark = [pytest.mark.timeout(300), pytest.mark.filterwarnings("ignore:stability_margins:UserWarning")]
T = 1e-3


def _row(rows, channel):
    return next(r for r in rows if r["channel"] == channel)


def _hand_pitch_loop(kp=5.84, kd=0.351, delay_periods=0):
    s = control.tf("s")
    g = control.c2d(48.35 / (s * s + 0.1264 * s + 40.91), T, "zoh")
    c = control.tf([kp + kd / T, -kd / T], [1, 0], T)
    loop = c * g
    if delay_periods:
        loop = loop * control.tf([1], [1] + [0] * delay_periods, T)
    return loop


def test_pd_margins_equal_python_control_on_a_loop_built_by_hand():
    rows = m.analyse(load_scenario("paper-nominal"), AutopilotConfig("pd"))
    gm, pm, _, _, wgc, _ = control.stability_margins(_hand_pitch_loop())
    r = _row(rows, "pitch")
    assert r["gm_db"] == pytest.approx(20 * math.log10(gm), abs=0.01)
    assert r["pm_deg"] == pytest.approx(pm, abs=0.01)
    assert r["pc_w_rad_s"] == pytest.approx(wgc, rel=1e-3)
    assert r["dm_ms"] == pytest.approx(1e3 * math.radians(pm) / wgc, rel=1e-3)
    w = m.frequency_grid(T)
    alpha, _, _ = control.disk_margins(_hand_pitch_loop(), w)
    assert r["disk_alpha"] == pytest.approx(float(alpha), rel=1e-3)


def test_the_gain_margin_and_the_delay_margin_are_on_the_edge_of_the_closed_loop_eigenvalues():
    """Three loops closed, brute-force eigenvalues: the tightest channel (roll) sets the edge."""
    s, c = load_scenario("paper-nominal"), AutopilotConfig("pd")
    rows = m.analyse(s, c)
    gm = min(r["gm_db"] for r in rows)
    assert m.closed_loop_spectral_radius(s, c, gain=10 ** ((gm - 0.05) / 20)) < 1.0
    assert m.closed_loop_spectral_radius(s, c, gain=10 ** ((gm + 0.05) / 20)) > 1.0
    dm_periods = min(r["dm_ms"] for r in rows) * 1e-3 / T
    assert m.closed_loop_spectral_radius(s, c, extra_delay_periods=math.floor(dm_periods)) < 1.0
    assert m.closed_loop_spectral_radius(s, c, extra_delay_periods=math.ceil(dm_periods) + 1) > 1.0
    # and the hand-built SISO pitch loop agrees on its own edge
    dm_pitch = _row(rows, "pitch")["dm_ms"] * 1e-3 / T
    for n, stable in ((math.floor(dm_pitch), True), (math.ceil(dm_pitch) + 1, False)):
        poles = control.poles(control.feedback(control.ss(_hand_pitch_loop(delay_periods=n)), 1))
        assert bool(np.max(np.abs(poles)) < 1.0) is stable


def test_the_fractional_command_delay_is_the_plants_piecewise_integration():
    """The modified hold of hil margins against Plant.step_timed under a 0.4 ms modelled delay."""
    s = replace(load_scenario("paper-nominal"), command_delay=CommandDelay(1.4e-3))
    a, b, c = m.continuous_plant(s)
    ad, bd, cd, whole = m.discrete_plant(a, b, c, T, 1.4e-3)
    assert whole == 1
    plant, timing = s.plant(), ModelledTiming(s.command_delay, T)
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, (60, 3))
    x = np.zeros(ad.shape[0])
    queue = [np.zeros(3)] * whole
    for k in range(60):
        assert np.allclose(cd @ x, (plant.state[2], plant.state[1], plant.state[0]), atol=1e-12)
        timing.answer(k, tuple(u[k]))
        plant.step_timed(timed(timing.due(k)))
        queue.append(u[k])
        x = ad @ x + bd @ queue.pop(0)


def test_the_describing_function_equals_quadrature_of_the_surface():
    config = AutopilotConfig("fuzzy")
    lay = config.fuzzy_layout
    for a, w in ((0.05, 20.0), (0.3, 60.0), (1e-6 * 0.5, 100.0)):
        d = (1 - np.exp(-1j * w * T)) / T
        n = m.describing_function(config, a, np.array([w]), T)[0]

        def f(th, a=a, d=d):
            return fuzzy_surface(lay, TABLE_I, a * math.sin(th), a * abs(d) * math.sin(th + np.angle(d)))

        b1 = quad(lambda th: f(th) * math.sin(th), 0, 2 * math.pi, limit=400)[0] / math.pi
        a1 = quad(lambda th: f(th) * math.cos(th), 0, 2 * math.pi, limit=400)[0] / math.pi
        assert n == pytest.approx((b1 + 1j * a1) / a, rel=2e-3, abs=1e-3)


def test_the_fuzzy_pd_has_higher_gain_and_less_delay_margin_and_none_with_the_realistic_servo():
    pd = m.analyse(load_scenario("paper-nominal"), AutopilotConfig("pd"))
    fz = m.analyse(load_scenario("paper-nominal"), AutopilotConfig("fuzzy"))
    assert _row(fz, "pitch")["pc_w_rad_s"] > 3 * _row(pd, "pitch")["pc_w_rad_s"]
    assert _row(fz, "pitch")["dm_ms"] < _row(pd, "pitch")["dm_ms"] / 3
    flight = m.analyse(load_scenario("realistic-flight"), AutopilotConfig("fuzzy"))
    assert all(not r["stable"] and r["dm_ms"] is None for r in flight)
    assert {r["point"] for r in flight} == {"flight t = 30 s", "flight t = 38 s", "flight t = 46 s"}


def test_time_domain_margins_agree_with_the_frequency_domain_for_the_pd():
    s, c = load_scenario("paper-nominal"), AutopilotConfig("pd")
    rows = m.analyse(s, c)
    td = m.time_domain(s, c, rows)
    r = _row(rows, "pitch")
    assert td["delay_stable_ms"] <= r["dm_ms"] + 1.0 and td["delay_unstable_ms"] >= r["dm_ms"] - 1.0
    assert td["delay_unstable_ms"] - td["delay_stable_ms"] <= 1.0  # bracketed within one period
    assert abs(td["gain_stable_db"] - r["gm_db"]) <= 0.5 and abs(td["gain_unstable_db"] - r["gm_db"]) <= 0.5


@pytest.mark.parametrize(("args", "needle"), [
    (["--scenario", "no-such-preset"], "no-such-preset"),
    (["--scenario", "STEPLESS"], "no step"),
    (["--scenario", "SLOW"], "too low a rate"),
    (["--scenario", "SIDEWAYS"], "beyond the model's domain"),  # 87 deg of yaw: the plant refuses it too
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    files = {"STEPLESS": "[command]\npitch_rad = 0.0\n", "SLOW": "[run]\nrate_hz = 5\n",
             "SIDEWAYS": "[coupling]\nkinematic = true\n\n[command]\nyaw_rad = 1.52\n"}
    for name, text in files.items():
        (tmp_path / f"{name}.toml").write_text(text)
    args = [str(tmp_path / f"{a}.toml") if a in files else a for a in args]
    p = subprocess.run([sys.executable, "-m", "hil.cli", "margins", *args], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr


def test_the_decay_rate_of_a_damped_oscillation_is_its_closed_form_sigma():
    """x = c + A exp(sigma t) sin(w t + p): the fitted rate is sigma, of either sign, whatever the
    level it oscillates about; a settled or non-finite signal is the decay's or growth's limit."""
    from hil.margins.rig import decay_rate_per_s

    t = np.arange(5000) / 1000.0
    for sigma in (-0.3, -0.1, 0.1, 0.4, 1.5):
        x = 0.87 + 0.01 * np.exp(sigma * t) * np.sin(22.9 * t + 0.3)
        assert decay_rate_per_s(x, 1000.0) == pytest.approx(sigma, abs=0.02), sigma
    assert decay_rate_per_s(np.full(5000, 0.87), 1000.0) == -np.inf
    assert decay_rate_per_s(np.r_[np.zeros(4000), np.nan, np.zeros(999)], 1000.0) == np.inf


def test_the_rig_confirms_the_delay_margin_within_a_period(tmp_path):
    """Lockstep (modelled delay) and realtime (a command-path delay fault): five periods either
    side of the PD's delay margin on paper-nominal, each judged from its recording by the damping
    it shows against the model's at the delays it really flew (the recording re-flown offline, each
    command at its recorded offset). Realtime flies the fault's delay plus the loop's own, and on
    a loaded machine less: a plant a period behind re-anchors its schedule, so simulated time
    skips (beside tools/cpu-hog 30-31 ms for 35.6 asked, docs/margins.md). A last-quarter envelope
    rule judged a realtime run five periods below the margin growing on a stranger's machine; a fit
    of the peaks' decay is not moved by one late period, and under a busy process on each core the
    median delay alone did not predict the run."""
    from hil.margins.rig import rig_check

    s, c = load_scenario("paper-nominal"), AutopilotConfig("pd")
    rows = m.analyse(s, c)
    boundary = _row(rows, "pitch")["dm_ms"]
    runs = rig_check(s, "pd", boundary, 5.0, out_dir=str(tmp_path), offsets_periods=(-5.0, 5.0))
    # Lockstep is deterministic. In realtime load moves the delays flown (by milliseconds) and can
    # open the loop (failsafe periods hold a command): under a busy process on each core the run
    # five periods above the margin decayed, and its re-flight with it. So each realtime run is
    # judged against the model at the delays it flew, not against a pattern.
    assert [(r["mode"], r["grows"]) for r in runs if r["mode"] == "lockstep"] == [("lockstep", False),
                                                                                  ("lockstep", True)]
    assert [r["mode"] for r in runs] == ["lockstep", "lockstep", "realtime", "realtime"]
    assert all(r["expected_from"] == "re-flight" for r in runs)
    # Each row whole (a repr of the list is cut short), so a disagreement shows both sigmas.
    assert all(r["agrees"] for r in runs), "\n".join(json.dumps(r) for r in runs)
    # Not asserted (timing): in realtime the delay flown is the fault's plus the loop's own.
    print("\nrig runs:", [(r["mode"], round(r["delay_asked_ms"], 3), r["actuation_delay_p50_ms"],
                           round(r["sigma_per_s"], 3), r["reflown_sigma_per_s"], round(r["model_sigma_per_s"], 3))
                          for r in runs])


def test_the_rig_shows_a_phase_stabilised_mode_growing_just_beyond_its_delay_margin(tmp_path):
    """flexible-flight with the phase-stabilising filter: the first bending mode's delay margin binds
    (about 8 ms against the rigid body's 27); the two-process rig in lockstep a period and a half
    either side of it, each run judged from its recording by the bending's growth as sensed.
    (Realtime, with a command-path delay fault, is what `hil margins --rig` adds; timing, so not
    asserted here.)"""
    from pathlib import Path

    from autopilot.config import load_autopilot_config
    from hil.margins.modes import binding_delay_margin_ms
    from hil.margins.rig import rig_check

    path = str(Path(__file__).resolve().parents[1] / "autopilot" / "configs" / "pd-flexible-flight-phase.toml")
    s, c = load_scenario("flexible-flight"), load_autopilot_config(path, "pd")
    boundary = min(binding_delay_margin_ms(r) for r in m.analyse(s, c) if r["channel"] == "pitch")
    assert 5.0 < boundary < 12.0
    runs = rig_check(s, "pd", boundary, 6.0, modes=("lockstep",), out_dir=str(tmp_path), config=c, config_path=path)
    assert [r["grows"] for r in runs] == [False, True], runs
    assert all(r["agrees"] for r in runs), runs


def test_the_loop_measured_in_the_rig_equals_the_analysis(tmp_path):
    """A multisine injected at the plant's pitch command in a lockstep rehearsal, the loop
    estimated from the recording alone: within 1 dB and 5 degrees near crossover, and the
    margins derived from the measurement within 10 % of hil margins'. Then with --config (a pitch
    lead/lag): the rig's autopilot runs the filter and the analysis beside it includes it; the
    filter's lead there is 20-40 degrees, so either side without it would miss."""
    from autopilot.config import load_autopilot_config
    from hil.margins.measure import measure

    r = measure(load_scenario("paper-nominal"), "pd", str(tmp_path / "plain"))
    near = [f for f in r["frequencies"] if 10.0 <= f["w_rad_s"] <= 60.0]
    assert len(near) >= 4
    for f in near:
        assert abs(f["measured_db"] - f["analysis_db"]) < 1.0
        assert abs((f["measured_deg"] - f["analysis_deg"] + 180) % 360 - 180) < 5.0
    a = r["analysis"]
    for key in ("pm_deg", "dm_ms", "pc_w_rad_s", "gm_db"):
        assert r["measured"][key] == pytest.approx(a[key], rel=0.1), key

    path = tmp_path / "lead.toml"
    path.write_text('[filters]\nrate_hz = 1000.0\n\n[[filters.pitch]]\nkind = "lead_lag"\nzero_rad_s = 40.0\n'
                    'pole_rad_s = 180.0\n', encoding="utf-8")
    config = load_autopilot_config(str(path), "pd")
    lead = measure(load_scenario("paper-nominal"), "pd", str(tmp_path / "lead"), config=config, config_path=str(path))
    for f, g in zip(lead["frequencies"], r["frequencies"]):
        if 10.0 <= f["w_rad_s"] <= 60.0:
            assert abs(f["measured_db"] - f["analysis_db"]) < 1.0, f
            assert abs((f["measured_deg"] - f["analysis_deg"] + 180) % 360 - 180) < 5.0, f
        if 20.0 <= f["w_rad_s"] <= 60.0:
            assert (f["measured_deg"] - g["measured_deg"] + 180) % 360 - 180 > 15.0, (f, g)  # the lead acts
    assert lead["analysis"]["pm_deg"] > a["pm_deg"] + 10.0


def test_the_timing_budget_reads_the_actuation_delay_against_each_channels_delay_margin(tmp_path):
    from hil.margins.budget import budget_for_run, format_budget
    from hil.offline.simulate import record_offline, simulate
    from logs.loop_metrics import run_results
    from logs.recording import read_recording

    s = replace(load_scenario("paper-nominal"), duration_s=0.3)
    path = record_offline(simulate(s, AutopilotConfig("pd")), s, "pd", tmp_path / "run.mcap")
    run = read_recording(path)
    loop = run_results(run)["loop"]
    assert loop["actuation_delay"]["max_us"] == 0.0  # offline: commands act at their state's instant
    rows = m.analyse(s, AutopilotConfig("pd"))
    dm = {r["channel"]: r["dm_ms"] for r in rows}
    loop["actuation_delay"] = {"p50_us": 1000.0, "p99_us": 4500.0, "max_us": 50_000.0}
    b = budget_for_run(run, loop, 0.12)
    assert b["channels"]["pitch"]["share"]["p99_us"] == pytest.approx(4.5 / dm["pitch"])
    flagged = " ".join(b["flags"])
    assert "roll: actuation delay p99" in flagged and "pitch: actuation delay p99" not in flagged  # 14 % vs 11 %
    assert "pitch: actuation delay max exceeds" in flagged
    assert "FLAG" in format_budget(b)


def test_an_oscillation_that_leaves_the_domain_is_said_not_raised():
    """The simulated check beside the harmonic balance runs exactly where the small signal grows:
    paper-coupled behind a 50 ms delay drives psi to the Euler singularity, which the study says
    (it once raised through hil margins)."""
    from hil.margins.nonlinear import simulated_oscillation
    from hil.margins.report import format_limit_cycle
    from plant_server.command_timing import CommandDelay

    s = replace(load_scenario("paper-coupled"), command_delay=CommandDelay(0.05))
    sim = simulated_oscillation(s, AutopilotConfig("pd"), duration_s=3.0)
    assert "Euler kinematics singular" in sim["diverged"], sim
    text = format_limit_cycle({"predicted": {"note": "n", "cycle": None}, "simulated": sim})
    assert "left the model's domain" in text
