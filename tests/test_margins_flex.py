"""`hil margins` with the structure in the loop against a pitch loop built by hand with
python-control (rigid body with slosh, two bending modes read through their slopes, a first-order
servo, the zero-order hold, a period of transport delay, the PD and a notch and lead/lag
cascade): the loop within 1e-6, the margins within 0.1 dB / 0.1 deg, and each mode's verdict."""

from __future__ import annotations

import math
from dataclasses import replace

import control
import numpy as np
import pytest

from autopilot.attitude import AutopilotConfig
from autopilot.filters import FilterConfig, FilterSection
from hil.margins import analysis as m
from hil.margins.modes import MODE_BAND, rigid
from plant_server.actuator import ActuatorConfig
from plant_server.flex import BendingMode, SloshMode, Structure
from plant_server.scenario import load_scenario

pytestmark = [pytest.mark.timeout(300), pytest.mark.filterwarnings("ignore:stability_margins:UserWarning")]
T = 1e-3
TAU_S = 0.01
BENDING = ((140.0, 0.005, 300.0, 0.15), (380.0, 0.005, 100.0, 0.10))
SLOSH = (8.0, 0.005, 0.05)
SECTIONS = (FilterSection("lead_lag", zero_rad_s=35.0, pole_rad_s=70.0),
            FilterSection("notch", frequency_rad_s=140.0, depth_db=30.0, width=0.2))


def _scenario(structure: bool = True):
    s = load_scenario("paper-nominal")
    s = replace(s, actuator=ActuatorConfig(servo="first_order", servo_time_constant_s=TAU_S, delay_periods=1))
    if not structure:
        return s
    return replace(s, structure=Structure(tuple(BendingMode("pitch", *b) for b in BENDING),
                                          (SloshMode("pitch", *SLOSH),)))


def _hand_loop(config: AutopilotConfig, structure: bool = True, filtered: bool = True):
    s = control.tf("s")
    a0, a1, b = 40.91, 0.1264, 48.35
    rigid_body = s * s + a1 * s + a0
    # Each piece in state space before they are combined: a product of polynomials this lightly
    # damped loses the loop's low frequencies to rounding.
    if structure:
        w, zeta, mu = SLOSH
        ds = s * s + 2 * zeta * w * s + w * w
        angle = control.ss(b * ds / (rigid_body * ds + mu * w * w * s * s))  # theta / delta with the slosh mass
        for wb, zb, g, sigma in BENDING:
            angle = control.parallel(angle, control.ss(sigma * g / (s * s + 2 * zb * wb * s + wb * wb)))
    else:
        angle = control.ss(b / rigid_body)
    plant = control.c2d(control.series(control.ss(1 / (TAU_S * s + 1)), angle), T, "zoh")
    kp, kd = config.pd_gains.kp, config.pd_gains.kd_s
    pd = control.ss(control.tf([kp + kd / T, -kd / T], [1, 0], T))
    loop = control.series(control.ss(control.tf([1], [1, 0], T)), plant, pd)  # a period of transport delay
    if filtered:
        for b0, b1, b2, a1_, a2_ in FilterConfig(pitch=SECTIONS).design(1000.0)[0]:
            loop = control.series(control.ss(control.tf([b0, b1, b2], [1.0, a1_, a2_], T)), loop)
    return loop


@pytest.mark.parametrize("filtered", [False, True])
def test_the_flexible_pitch_loop_equals_one_built_by_hand(filtered):
    config = AutopilotConfig("pd", filters=FilterConfig(pitch=SECTIONS) if filtered else FilterConfig())
    w = m.frequency_grid(T)
    c = m.filtered_controllers(config, m.controller_response(config, w, T), w, 1000.0)
    ours = m.broken_loop(m.plant_response(_scenario(), w), c, 0)
    hand = _hand_loop(config, filtered=filtered)
    expected = np.asarray(control.frequency_response(hand, w).complex).ravel()
    assert np.max(np.abs(ours - expected) / np.abs(expected)) < 1e-6

    row = next(r for r in m.analyse(_scenario(), config) if r["channel"] == "pitch")
    rigid_hand = _hand_loop(config, structure=False, filtered=filtered)
    gm, pm, _, _, _, _ = control.stability_margins(rigid_hand)
    assert row["gm_db"] == pytest.approx(20 * math.log10(gm), abs=0.1)
    assert row["pm_deg"] == pytest.approx(pm, abs=0.1)
    first = next(md for md in row["modes"] if md["frequency_rad_s"] == 140.0)
    fine = np.linspace(140.0 / MODE_BAND, 140.0 * MODE_BAND, 40001)  # the hand loop's peak, finely sampled
    peak = np.max(np.abs(np.asarray(control.frequency_response(hand, fine).complex).ravel()))
    assert first["peak_db"] == pytest.approx(20 * math.log10(peak), abs=0.1)
    def mode_grows(extra_periods: int) -> bool:
        delayed = control.series(control.ss(control.tf([1], [1] + [0] * extra_periods, T)), hand) \
            if extra_periods else hand
        poles = control.feedback(delayed, 1).poles()
        frequency = np.abs(np.angle(poles)) / T
        near = (frequency >= 140.0 / MODE_BAND) & (frequency <= 140.0 * MODE_BAND)
        return bool(np.any((np.abs(poles) >= 1.0) & near))

    assert (first["status"] == "UNSTABLE") == mode_grows(0)
    if first["status"] == "phase-stabilised":
        # The extra delay it bears: a whole period short of it the mode holds, a period past it, it grows.
        periods = first["dm_ms"] * 1e-3 / T
        assert not mode_grows(math.floor(periods)) and mode_grows(math.ceil(periods))
    if filtered:
        assert first["status"] == "gain-stabilised" and first["attenuation_db"] >= 6.0
        assert not mode_grows(20)  # no delay moves a gain-stabilised mode
    # Taking the structure out leaves the rigid vehicle: flexible-flight without it is realistic-flight.
    for t in (-8.0, 0.0, 8.0):
        np.testing.assert_array_equal(m.plant_response(rigid(load_scenario("flexible-flight")), w, t),
                                      m.plant_response(load_scenario("realistic-flight"), w, t))


PHASE_CONFIG = "autopilot/configs/pd-flexible-flight-phase.toml"
GAIN_CONFIG = "autopilot/configs/pd-flexible-flight.toml"


def _config(path: str) -> AutopilotConfig:
    from pathlib import Path

    from autopilot.config import load_autopilot_config

    return load_autopilot_config(str(Path(__file__).resolve().parents[1] / path), "pd")


@pytest.mark.parametrize("path", [GAIN_CONFIG, PHASE_CONFIG])
def test_the_shipped_filters_meet_the_targets_on_flexible_flight(path):
    """Rigid GM >= 6 dB and PM >= 30 deg at every schedule point and channel; the first bending
    mode gain-stabilised by >= 6 dB (the notch) or phase-stabilised with >= 30 deg (the all-pass),
    whose delay margin then binds: the margin the rig's latency spends."""
    from hil.margins.modes import binding, binding_delay_margin_ms

    rows = m.analyse(load_scenario("flexible-flight"), _config(path))
    for r in rows:
        assert r["stable"] and r["gm_db"] >= 6.0 and r["pm_deg"] >= 30.0, r
        for md in r["modes"]:
            if md["kind"] == "bending" and md["frequency_rad_s"] == 140.0:
                if path == GAIN_CONFIG:
                    assert md["status"] == "gain-stabilised" and md["attenuation_db"] >= 6.0
                else:
                    assert md["status"] == "phase-stabilised" and md["pm_deg"] >= 30.0
                    assert binding_delay_margin_ms(r) == md["dm_ms"] < r["dm_ms"]
                    assert binding(r)[1] == "bending 140 rad/s"


def test_a_delay_a_little_beyond_the_modes_margin_makes_it_grow_and_a_little_below_does_not():
    """The model flown offline as the rig flies it (hil/margins/rig.py: no noise, no disturbance),
    a period and a half either side of the phase-stabilised mode's delay margin."""
    from hil.margins.analysis import clean
    from hil.margins.modes import binding_delay_margin_ms
    from hil.margins.rig import model_judgement

    s = load_scenario("flexible-flight")
    config = _config(PHASE_CONFIG)
    dm_ms = min(binding_delay_margin_ms(r) for r in m.analyse(s, config) if r["channel"] == "pitch")
    flown = replace(clean(s), duration_s=6.0)
    below, sigma_below = model_judgement(flown, config, dm_ms - 1.5, [0])
    beyond, sigma_beyond = model_judgement(flown, config, dm_ms + 1.5, [0])
    assert not below and beyond, (dm_ms, sigma_below, sigma_beyond)


def test_the_time_domain_finds_the_phase_stabilised_modes_delay_margin_within_a_period():
    from hil.margins.modes import binding_delay_margin_ms

    s, config = load_scenario("flexible-flight"), _config(PHASE_CONFIG)
    rows = m.analyse(s, config)
    dm_ms = min(binding_delay_margin_ms(r) for r in rows if r["channel"] in ("pitch", "yaw"))
    td = m.time_domain(s, config, rows)
    assert td["channels_judged"] == ["pitch", "yaw"]
    assert td["delay_stable_ms"] < td["delay_unstable_ms"]
    assert abs(td["delay_stable_ms"] - dm_ms) < 1.0 and abs(td["delay_unstable_ms"] - dm_ms) < 1.0, (td, dm_ms)


def test_the_fuzzy_amplitude_study_reads_the_margins_as_analyse_does():
    """Each row of the amplitude study is analyse's rigid margins at that error amplitude (the
    first schedule point, pitch): on flexible-flight with its structural filters, whose lead
    moves the phase margin by tens of degrees, the study once left them (and the modes' grid)
    out and printed another loop's margins beside analyse's rows."""
    from pathlib import Path

    from autopilot.config import load_autopilot_config
    from hil.margins import report

    path = Path(__file__).resolve().parents[1] / "autopilot" / "configs" / "fuzzy-flexible-flight.toml"
    s, c = load_scenario("flexible-flight"), load_autopilot_config(str(path), "fuzzy")
    [study] = report.amplitude_study(s, c, amplitudes=(1.0,))
    first = next(r for r in m.analyse(s, c, amplitude_rad=1.0, with_radius=False) if r["channel"] == "pitch")
    for key in ("gm_db", "pm_deg", "pc_w_rad_s", "dm_ms"):
        assert study[key] == first[key], key
    assert study["dm_ms"] is not None  # a loop with a delay margin at all: the unfiltered one has none here


def test_a_mode_past_nyquist_is_said_not_judged_and_the_others_are():
    """A second bending mode at 6000 rad/s on a 1 kHz loop (Nyquist 3142 rad/s): no band of the
    grid is its own, so it is said (not a crash, as it was), and the first mode is judged as
    without it. The table prints it."""
    from hil.margins import report
    from hil.margins.modes import ABOVE_NYQUIST

    s = load_scenario("flexible-flight")
    first = s.structure.bending[0]
    far = replace(s, structure=replace(s.structure, bending=(first, replace(first, frequency_rad_s=6000.0))),
                  schedule=None)
    alone = replace(s, structure=replace(s.structure, bending=(first,)), schedule=None)
    rows, base = m.analyse(far, AutopilotConfig("pd")), m.analyse(alone, AutopilotConfig("pd"))
    pitch = next(r for r in rows if r["channel"] == "pitch")
    statuses = [md["status"] for md in pitch["modes"]]
    assert statuses[1] == ABOVE_NYQUIST and pitch["modes"][1]["peak_db"] is None
    assert statuses[0] == next(r for r in base if r["channel"] == "pitch")["modes"][0]["status"]
    assert ABOVE_NYQUIST in report.format_modes(rows)
