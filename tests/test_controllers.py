"""Controllers against independent references: python-control closed loops, scikit-fuzzy."""

from __future__ import annotations

import json
from dataclasses import replace

import control as ct
import numpy as np
import pytest
import skfuzzy as fuzz

from autopilot.attitude import AutopilotConfig
from autopilot.cli import main as autopilot_main
from autopilot.fuzzy import SET_NAMES, TABLE_I, FuzzyPDController, MembershipLayout, fuzzy_surface
from autopilot.pd import PAPER_KD_S, PAPER_KP, PDController, PDGains
from hil.offline.simulate import simulate
from plant_server.scenario import load_scenario

A0, A1, B = 40.91, 0.1264, 48.35


def test_pd_steady_state_error_equals_closed_form():
    tr = simulate(load_scenario("paper-nominal"), AutopilotConfig("pd"))
    expected = 40.91 / (40.91 + 48.35 * 5.84)
    assert tr.metrics()["pitch"]["sse"] == pytest.approx(expected, abs=1e-6)
    assert expected == pytest.approx(0.12655, abs=1e-5)


def test_pd_pitch_matches_python_control_discrete_loop():
    """Sampled loop: ZOH plant, backward-difference PD, sample k -> command k held to k+1."""
    dt = 1e-3
    plant_z = ct.c2d(ct.tf([B], [1, A1, A0]), dt, method="zoh")
    pd_z = ct.tf([PAPER_KP + PAPER_KD_S / dt, -PAPER_KD_S / dt], [1, 0], dt)
    loop = ct.feedback(pd_z * plant_z, 1)
    n = 3001
    _, y_ref = ct.step_response(loop, np.arange(n) * dt)
    tr = simulate(load_scenario("paper-nominal"), AutopilotConfig("pd"))
    # RK4 at 1 ms against the exact ZOH discretisation: agreement to ~1e-9 rad.
    np.testing.assert_allclose(tr.angle("pitch"), y_ref, atol=1e-8)


def test_pd_pitch_approaches_python_control_continuous_loop_at_high_rate():
    loop = ct.feedback(ct.tf([PAPER_KD_S, PAPER_KP], [1]) * ct.tf([B], [1, A1, A0]), 1)
    # The kick kd/dt (7000 rad at 20 kHz) must not clip: this compares linear loops.
    scenario = replace(load_scenario("paper-nominal"), rate_hz=20000.0, duration_s=1.0).with_swing_limit(1e6)
    tr = simulate(scenario, AutopilotConfig("pd"))
    _, y_ref = ct.step_response(loop, tr.t_s)
    # The sampled loop converges to the continuous one as O(dt): 50 us -> ~1e-3 rad.
    assert np.max(np.abs(tr.angle("pitch") - y_ref)) < 5e-3


def test_pd_derivative_options():
    plain = PDController(PDGains())
    assert plain(1.0, 0.0, 1e-3) == pytest.approx(PAPER_KP + PAPER_KD_S * 1000.0)
    on_measurement = PDController(PDGains(derivative_on_measurement=True))
    assert on_measurement(1.0, 0.0, 1e-3) == pytest.approx(PAPER_KP)  # no kick on a reference step
    assert on_measurement(1.0, 0.01, 1e-3) == pytest.approx(PAPER_KP * 0.99 - PAPER_KD_S * 10.0)
    tau = 0.01
    filtered = PDController(PDGains(derivative_filter_tau_s=tau))
    alpha = 1e-3 / (tau + 1e-3)
    assert filtered(1.0, 0.0, 1e-3) == pytest.approx(PAPER_KP + PAPER_KD_S * alpha * 1000.0)


def _skfuzzy_surface(layout: MembershipLayout, e: float, de: float) -> float:
    """Independent construction: scikit-fuzzy triangles, explicit rule loop, centre average."""

    def degrees(centers: tuple[float, ...], x: float) -> list[float]:
        x = min(max(x, centers[0]), centers[-1])  # inputs saturate at the outer sets
        out = []
        for k, c in enumerate(centers):
            lo = centers[k - 1] if k > 0 else c
            hi = centers[k + 1] if k < len(centers) - 1 else c
            out.append(float(fuzz.trimf(np.array([x]), [lo, c, hi])[0]))
        return out

    mu_e = degrees(layout.error_centers_rad, e)
    mu_de = degrees(layout.error_rate_centers_rad_s, de)
    num = den = 0.0
    for i in range(7):
        for j in range(7):
            w = min(mu_e[i], mu_de[j])
            num += w * TABLE_I[i][j]
            den += w
    return num / den


@pytest.mark.parametrize("layout", [MembershipLayout(), MembershipLayout.uniform()], ids=["default", "uniform"])
def test_fuzzy_equals_scikit_fuzzy_at_random_points(layout):
    rng = np.random.default_rng(20261212)
    points = np.column_stack([rng.uniform(-0.9, 0.9, 3000), rng.uniform(-35.0, 35.0, 3000)])
    ours = np.array([fuzzy_surface(layout, TABLE_I, e, de) for e, de in points])
    ref = np.array([_skfuzzy_surface(layout, e, de) for e, de in points])
    outside = (np.abs(points[:, 0]) > 0.5) | (np.abs(points[:, 1]) > 20.0)
    assert outside.sum() > 1000 and (~outside).sum() > 500  # both regions exercised
    np.testing.assert_allclose(ours, ref, atol=1e-9)


def test_surface_cli_at_set_centres_returns_table_i(capsys):
    layout = MembershipLayout()
    args = ["surface", "--json"]
    for e in layout.error_centers_rad:
        for de in layout.error_rate_centers_rad_s:
            args += ["--at", f"{e},{de}"]
    assert autopilot_main(args) == 0
    points = json.loads(capsys.readouterr().out)
    assert len(points) == 49
    for k, pt in enumerate(points):
        assert pt["u"] == TABLE_I[k // 7][k % 7], (SET_NAMES[k // 7], SET_NAMES[k % 7])


def test_surface_cli_writes_csv_and_png(tmp_path):
    csv_path, png_path = tmp_path / "s.csv", tmp_path / "s.png"
    assert autopilot_main(["surface", "--csv", str(csv_path), "--png", str(png_path)]) == 0
    rows = csv_path.read_text().splitlines()
    assert rows[0] == "e_rad,de_rad_s,u_rad" and len(rows) == 1 + 61 * 61
    values = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    assert values[:, 2].min() == -21 and values[:, 2].max() == 21  # clamped beyond the universes
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png_path.stat().st_size > 20000


def test_fuzzy_sign_convention_fact_a():
    """TABLE I is stabilising fed e = angle - reference; negating it (e = reference - angle) diverges."""
    scenario = load_scenario("paper-nominal")
    good = simulate(scenario, AutopilotConfig("fuzzy")).angle("pitch")
    assert abs(good[-1] - 1.0) < 0.02

    class Flipped(FuzzyPDController):
        def __call__(self, reference_rad: float, angle_rad: float, dt_s: float) -> float:
            return super().__call__(angle_rad, reference_rad, dt_s)

    flipped = Flipped()
    angle, rate, dt = 0.0, 0.0, 1e-3
    peak = 0.0
    for _ in range(3000):  # explicit Euler is enough to see the loop leave
        u = flipped(1.0, angle, dt)
        acc = -A0 * angle - A1 * rate + B * u
        rate += acc * dt
        angle += rate * dt
        peak = max(peak, abs(angle - 1.0))
    assert peak > 1.0  # never settles near the reference


def test_fuzzy_default_layout_gives_paper_steady_state_error():
    tr = simulate(load_scenario("paper-nominal"), AutopilotConfig("fuzzy"))
    assert tr.metrics()["pitch"]["sse"] == pytest.approx(0.015, abs=5e-4)
    # Closed form for a Ruspini layout: at rest, F(-sse, 0) = (7/c1) sse = (a0/b)(1 - sse).
    c1 = MembershipLayout().error_centers_rad[4]
    k = A0 / B
    assert tr.metrics()["pitch"]["sse"] == pytest.approx(k / (k + 7.0 / c1), abs=1e-6)


def test_layout_validation():
    with pytest.raises(ValueError, match="strictly increasing"):
        MembershipLayout(error_centers_rad=(0, 1, 2, 3, 3, 4, 5))
    with pytest.raises(ValueError, match="7 set centres"):
        MembershipLayout(error_rate_centers_rad_s=(1.0, 2.0))
