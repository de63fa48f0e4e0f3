"""The batch engine's lanes equal the scalar loop (`hil simulate`) to 1e-9, on every preset and
on dispersed `realistic-flight` cases: the second-order servo, the integrated attitude, the dead
band, the schedule, one and two physics substeps, both controllers (issue: the twins were held
together by a test that covered none of these)."""

from __future__ import annotations

from dataclasses import replace
from importlib import resources

import numpy as np
import pytest

from autopilot.attitude import AutopilotConfig
from hil.campaign.spec import load_spec
from hil.offline.batch import simulate_batch
from hil.offline.simulate import simulate
from plant_server.scenario import PRESET_PACKAGE, load_scenario, preset_names

TOLERANCE = 1e-9

SPEC = """
name = "realistic-dispersions"
scenario = "base.toml"
controllers = ["pd", "fuzzy"]
runs = {runs}
seed = {seed}
batch_size = 64
[dispersions]
"actuator.servo_natural_frequency_rad_s" = {{ uniform = [50.0, 90.0] }}
"actuator.rate_limit_rad_s" = {{ uniform = [5.0, 20.0] }}
"actuator.dead_band_rad" = {{ uniform = [0.0, 0.001] }}
"sensors.seed" = {{ integers = [0, 1000] }}
"disturbance.seed" = {{ integers = [0, 1000] }}
"vehicle.roll_control_per_s2" = {{ normal = {{ mean_pct = 0, sd_pct = 10 }} }}
"vehicle.ix_over_ic" = {{ uniform = [0.0, 0.1] }}
"vehicle.schedule.start_time_s" = {{ uniform = [32.0, 44.0] }}
"""


def _compare(scenarios, configs) -> float:
    run = simulate_batch(scenarios, configs, keep_trajectories=True)
    worst = 0.0
    for lane, (s, cfg) in enumerate(zip(scenarios, configs, strict=True)):
        scalar = simulate(s, cfg)
        assert len(scalar.state) == run.angles.shape[0], lane  # neither stopped early
        worst = max(worst, float(np.max(np.abs(run.angles[:, lane, :] - scalar.state[:, :3]))))
        for ch, m in scalar.metrics().items():
            for name, value in m.items():
                got = run.metrics[lane][f"{ch}.{name}"]
                assert (got is None) == (value is None), (lane, ch, name, got, value)
                # Relative for large values: overshoot over a final value near zero can be 5e3.
                assert value is None or abs(got - value) <= TOLERANCE * max(1.0, abs(value)), \
                    (lane, ch, name, got, value)
    return worst


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
@pytest.mark.parametrize("preset", preset_names())
def test_every_preset_flown_by_a_lane_equals_the_scalar_loop(preset, controller):
    s = load_scenario(preset)
    assert _compare([s], [AutopilotConfig(controller)]) <= TOLERANCE


@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
@pytest.mark.parametrize("preset", ["realistic-flight", "flexible-flight"])
def test_a_lane_flies_the_countdown_as_the_scalar_loop_does(preset, controller):
    """The terminal count moves the sensors' random numbers, their delay and the controllers'
    state before T-0: lanes with and without one, beside the scalar loop."""
    s = load_scenario(preset)
    counted = replace(s, countdown_s=0.2, duration_s=1.0)
    assert counted.countdown_periods("offline") > 0
    assert _compare([counted, replace(s, duration_s=1.0)], [AutopilotConfig(controller)] * 2) <= TOLERANCE


@pytest.mark.timeout(600)
@pytest.mark.parametrize("substeps", [1, 2])
@pytest.mark.parametrize("controller", ["pd", "fuzzy"])
def test_dispersed_realistic_flight_lanes_equal_the_scalar_loop(tmp_path, substeps, controller):
    base = (resources.files(PRESET_PACKAGE) / "realistic-flight.toml").read_text(encoding="utf-8")
    base = base.replace("duration_s = 3.0", f"duration_s = 1.0\nphysics_substeps = {substeps}")
    base = base.replace("pitch_gust_start_s = 1.0", "pitch_gust_start_s = 0.4")  # inside the shortened run
    (tmp_path / "base.toml").write_text(base)
    (tmp_path / "spec.toml").write_text(SPEC.format(runs=50, seed=40 + substeps))
    spec = load_spec(tmp_path / "spec.toml")
    cases = [spec.case(spec.draws(c), controller) for c in range(50)]  # 4 x 50 = 200 dispersed cases
    assert _compare([s for s, _ in cases], [cfg for _, cfg in cases]) <= TOLERANCE


def test_a_lane_that_leaves_the_domain_fails_where_the_scalar_loop_does():
    """paper-coupled behind a 50 ms command delay: the PD's yaw drives psi to the Euler
    singularity. The lane fails in the same period as the scalar loop raises, and none of its
    metrics is reported (limit times included: it stopped before counting them), while a lane
    beside it that stays in the domain is unaffected."""
    import re

    from plant_server.command_timing import CommandDelay
    from plant_server.vehicle import ModelDomainError

    nominal = load_scenario("paper-coupled")
    late = replace(nominal, command_delay=CommandDelay(0.05))
    with pytest.raises(ModelDomainError) as raised:
        simulate(late, AutopilotConfig("pd"))
    step = int(re.search(r"\(step (\d+)\)", str(raised.value)).group(1))
    run = simulate_batch([late, nominal], [AutopilotConfig("pd")] * 2)
    failed, fine = run.metrics
    assert failed["failed"] and f"(step {step})" in failed["error"], failed["error"]
    assert all(v is None for k, v in failed.items() if k not in ("failed", "error")), failed
    assert not fine["failed"] and fine["pitch.rate_limit_s"] is not None and fine["pitch.sse"] is not None
