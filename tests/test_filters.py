"""Structural filters (autopilot/filters.py) against scipy.signal: each section's coefficients
equal scipy's bilinear transform at the prewarped rate, its response equals the prototype's at
its own frequency, a cascade filters as sosfilt does, and a bumpless start settles as sosfilt_zi."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
from autopilot.filters import ChannelFilter, FilterConfig, FilterSection, response

RATE_HZ = 1000.0
SECTIONS = [
    FilterSection("notch", frequency_rad_s=140.0, depth_db=30.0, width=0.2),
    FilterSection("notch", frequency_rad_s=2500.0, depth_db=12.0, width=0.05),
    FilterSection("low_pass", frequency_rad_s=80.0, damping_ratio=0.5),
    FilterSection("lead_lag", zero_rad_s=35.0, pole_rad_s=70.0),
    FilterSection("lead_lag", zero_rad_s=200.0, pole_rad_s=20.0),  # a lag
    FilterSection("all_pass", frequency_rad_s=130.0, damping_ratio=0.15),
]


def _prototype(section: FilterSection) -> tuple[list[float], list[float], float]:
    """The continuous prototype written out from the doc's formulas, independently of the code."""
    if section.kind == "notch":
        w, zp = section.frequency_rad_s, section.width
        zz = zp * 10 ** (-section.depth_db / 20)
        return [1, 2 * zz * w, w * w], [1, 2 * zp * w, w * w], w
    if section.kind == "low_pass":
        w, z = section.frequency_rad_s, section.damping_ratio
        return [w * w], [1, 2 * z * w, w * w], w
    if section.kind == "all_pass":
        w, z = section.frequency_rad_s, section.damping_ratio
        return [1, -2 * z * w, w * w], [1, 2 * z * w, w * w], w
    wz, wp = section.zero_rad_s, section.pole_rad_s
    return [1 / wz, 1], [1 / wp, 1], math.sqrt(wz * wp)


@pytest.mark.parametrize("section", SECTIONS, ids=lambda s: s.kind)
def test_each_section_is_scipys_bilinear_transform_prewarped_at_its_frequency(section):
    num, den, w0 = _prototype(section)
    b0, b1, b2, a1, a2 = section.coefficients(RATE_HZ)
    # Prewarping at w0 is the plain bilinear transform at fs' = w0 / (2 tan(w0 T / 2)).
    fs = w0 / (2 * math.tan(w0 / (2 * RATE_HZ)))
    bz, az = signal.bilinear(num, den, fs=fs)
    bz, az = np.pad(bz, (0, 3 - len(bz))), np.pad(az, (0, 3 - len(az)))
    np.testing.assert_allclose([b0, b1, b2], bz / az[0], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose([1.0, a1, a2], az / az[0], rtol=1e-12, atol=1e-14)
    # At its own frequency the discrete section responds exactly as the prototype.
    _, h_analog = signal.freqs(num, den, worN=[w0])
    _, h_digital = signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=[w0 / RATE_HZ])
    assert abs(h_digital[0] - h_analog[0]) < 1e-9
    assert abs(response(np.array([[b0, b1, b2, a1, a2]]), np.array([w0]), RATE_HZ)[0] - h_digital[0]) < 1e-12


def test_a_notch_is_its_depth_down_at_its_centre():
    s = SECTIONS[0]
    h = response(np.array([s.coefficients(RATE_HZ)]), np.array([s.frequency_rad_s]), RATE_HZ)[0]
    assert 20 * math.log10(abs(h)) == pytest.approx(-s.depth_db, abs=1e-9)


def test_an_all_pass_turns_the_phase_and_keeps_the_gain():
    s = SECTIONS[-1]
    sos = np.array([s.coefficients(RATE_HZ)])
    w = np.array([1.0, 25.0, 130.0, 500.0])
    h = response(sos, w, RATE_HZ)
    np.testing.assert_allclose(np.abs(h), 1.0, atol=1e-12)
    assert math.degrees(np.angle(h[2])) == pytest.approx(-180.0, abs=1e-6) or \
        math.degrees(np.angle(h[2])) == pytest.approx(180.0, abs=1e-6)


def test_a_cascade_filters_as_scipys_sosfilt_and_settles_as_sosfilt_zi():
    config = FilterConfig(pitch=tuple(SECTIONS[:4]))
    sos5 = config.design(RATE_HZ)[0]
    sos = np.column_stack([sos5[:, :3], np.ones(len(sos5)), sos5[:, 3:]])
    x = np.random.default_rng(1).standard_normal(3000)
    f = ChannelFilter(sos5)
    ours = np.array([f(v) for v in x])
    np.testing.assert_allclose(ours, signal.sosfilt(sos, x), rtol=1e-10, atol=1e-12)
    f.prime(0.3)
    np.testing.assert_allclose(f.state, signal.sosfilt_zi(sos) * 0.3, rtol=1e-10, atol=1e-12)
    assert f(0.3) == pytest.approx(0.3, abs=1e-12)  # DC gain 1: settled on 0.3, it stays there


def test_the_autopilot_filters_each_channel_before_its_law_and_resets_them_with_it():
    notch = FilterConfig(pitch=(SECTIONS[0],))
    a = AttitudeAutopilot(AutopilotConfig("pd", filters=notch), RATE_HZ)
    b = AttitudeAutopilot(AutopilotConfig("pd"), RATE_HZ)
    wave = [0.01 * math.sin(140.0 * k / RATE_HZ) for k in range(400)]
    ua = [a((0.0, 0.0, 0.0), (v, v, v), 1 / RATE_HZ) for v in wave]
    ub = [b((0.0, 0.0, 0.0), (v, v, v), 1 / RATE_HZ) for v in wave]
    pitch_a, pitch_b = np.array([u[0] for u in ua]), np.array([u[0] for u in ub])
    assert np.std(pitch_a[200:]) < 0.1 * np.std(pitch_b[200:])  # the notch took the 140 rad/s out
    assert [u[1] for u in ua] == [u[1] for u in ub]  # yaw has no filter: untouched
    fresh = AttitudeAutopilot(AutopilotConfig("pd", filters=notch), RATE_HZ)
    assert np.all(fresh.filters[0].state == 0.0)  # at rest
    assert AttitudeAutopilot(AutopilotConfig("pd", filters=notch), 500.0).filters[0].sos[0, 1] != \
        a.filters[0].sos[0, 1]  # designed for the rate it is given


def test_a_config_written_out_reads_back_equal():
    """A campaign case's autopilot goes to a re-flight as the autopilot's own file."""
    from pathlib import Path

    from autopilot.config import autopilot_config_from_text, autopilot_config_toml, load_autopilot_config

    configs = Path(__file__).resolve().parents[1] / "autopilot" / "configs"
    for path in sorted(configs.glob("*.toml")):
        for controller in ("pd", "fuzzy"):
            config = load_autopilot_config(str(path), controller)
            assert autopilot_config_from_text(autopilot_config_toml(config), controller, "x") == config
    section = FilterSection("raw", b=(0.5, 0.5, 0.0), a=(1.0, 0.0, 0.0))
    raw = AutopilotConfig("pd", filters=FilterConfig(roll=(section,)))
    assert autopilot_config_from_text(autopilot_config_toml(raw), "pd", "x") == raw


def test_the_node_designs_its_filters_for_the_announced_rate_and_recovers_from_one_it_cannot():
    """A plant at a rate the filters cannot be designed for: no state answered (counted); the next
    run at the configured rate answers again; filter states are reset with each run."""
    from autopilot.node import AutopilotNode
    from protocols.memory import MemoryLink

    config = AutopilotConfig("pd", filters=FilterConfig(pitch=(SECTIONS[0],)))  # a notch at 140 rad/s
    node = AutopilotNode(MemoryLink.pair()[1], config)  # nothing is sent; a new run resets its polling
    node._filters_for(40.0)  # Nyquist 125.7 rad/s: the notch cannot be designed
    assert node._filter_problem is not None
    node._filters_for(RATE_HZ)
    assert node._filter_problem is None and node.autopilot.rate_hz == RATE_HZ
    node._filters_for(500.0)
    assert node.autopilot.rate_hz == 500.0
    ap = node.autopilot
    for k in range(50):
        ap((0.0, 0.0, 0.0), (0.01 * math.sin(0.3 * k), 0.0, 0.0), 1 / 500.0)
    assert np.any(ap.filters[0].state != 0.0)
    node._last_state = object()  # type: ignore[assignment]  # a run was flown
    node._new_run()
    assert node.autopilot is not ap and np.all(node.autopilot.filters[0].state == 0.0)
    assert node.autopilot.rate_hz == 500.0  # the announced rate kept for the next run
    node.autopilot.prime((0.0, 0.0, 0.0), (0.2, 0.0, 0.0))
    assert node.autopilot.filters[0](0.2) == pytest.approx(0.2, abs=1e-12)  # bumpless: settled on the angle
