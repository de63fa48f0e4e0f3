"""A vehicle that pitches past a half turn: the wire carries Euler angles that wrap (MAVLink's
quaternion gives theta in (-pi, pi]), so the autopilot sees the attitude 2 pi away. Issue 27's
run that flew 1.993 (sse 5.36) while its re-flight gave 3.930 (sse 0.127) was this: a slow first
exchange held the PD's kick for some 6 periods, the pitch passed pi, and the autopilot flew the
vehicle a full turn on to 1 + 2 pi; the re-flight fed the autopilot unwrapped angles. The plant
now flags it, and the re-flight sees what the wire carried."""

from __future__ import annotations

import math

import pytest

from autopilot.attitude import AttitudeAutopilot, AutopilotConfig
from hil.offline.replay import replay_tolerance_rad
from hil.rig.rehearse import Rehearsal, run_rehearsal
from plant_server.scenario import load_scenario
from protocols.validate import angles_as_carried, attitude_leaves_the_wire

WRAP = """name = "past-a-half-turn"
[coupling]
inertia = false
kinematic = false
earth_rotation = false
[command]
pitch_rad = 3.0
[actuator]
swing_limit_rad = 2000.0
[run]
duration_s = 1.0
rate_hz = 1000
"""


def test_the_wire_carries_a_pitch_past_pi_a_turn_away():
    phi, psi, theta = angles_as_carried("mavlink", 0.0, 0.0, 3.2)
    assert theta == pytest.approx(3.2 - 2 * math.pi, abs=1e-12) and abs(phi) < 1e-12 and abs(psi) < 1e-12
    assert angles_as_carried("can", 0.0, 0.0, 3.2)[2] == pytest.approx(3.2 - 2 * math.pi, abs=1e-12)
    assert angles_as_carried("memory", 0.0, 0.0, 3.2)[2] == 3.2
    assert angles_as_carried(None, 0.0, 0.0, 3.2)[2] == 3.2  # a recording that does not say: as recorded
    assert attitude_leaves_the_wire("mavlink", 0.0, 0.0, 3.2) and not attitude_leaves_the_wire("mavlink", 0.1, 0.2, 3.1)
    assert attitude_leaves_the_wire("mavlink", 0.0, 1.6, 0.0) and not attitude_leaves_the_wire("can", 0.0, 1.6, 0.0)


def test_a_recording_that_names_no_transport_is_judged_at_the_looser_float_tolerance():
    assert replay_tolerance_rad(None) == replay_tolerance_rad("mavlink") > replay_tolerance_rad("memory")


def test_the_issue_run_is_the_wrap_a_kick_held_six_periods_ends_a_turn_away():
    """Offline, the paper PD's first command held for 6 periods: fed the angles as MAVLink carries
    them the vehicle settles at 1 + 2 pi less the paper loop's steady error (sse 5.36, the
    issue's figure); fed them unwrapped it comes back to 0.873 (sse 0.127, the re-flight's)."""
    scenario = load_scenario("paper-nominal")
    finals = {}
    for transport in ("mavlink", "memory"):
        plant, autopilot = scenario.plant(), AttitudeAutopilot(AutopilotConfig("pd"))
        first = None
        for k in range(3001):
            s = plant.state
            phi, psi, theta = angles_as_carried(transport, s[0], s[1], s[2])
            u = autopilot(scenario.command.as_tuple(), (theta, psi, phi), plant.period_s)
            first = u if first is None else first
            plant.step(first if k < 6 else u)
        finals[transport] = plant.state[2]
    assert abs(finals["mavlink"] - 1.0) == pytest.approx(5.36, abs=0.01)
    assert abs(finals["memory"] - 1.0) == pytest.approx(0.127, abs=0.001)


def test_a_run_past_a_half_turn_is_flagged_and_its_re_flight_agrees(tmp_path, free_udp_port):
    scenario = tmp_path / "wrap.toml"
    scenario.write_text(WRAP, encoding="utf-8")
    res = run_rehearsal(Rehearsal(str(scenario), "mavlink", "lockstep", "pd", str(tmp_path / "wrap.mcap"),
                                  free_udp_port, quiet=True))
    assert res["exit_status"]["plant"] == 0
    assert res["plant"]["attitude_wrapped"] >= 1
    assert any("carries as itself" in f for f in res["plant"]["flags"])
    assert any("carries as itself" in f for f in res["flags"])  # the review's, from the recording
    assert res["explanation"]["agrees"], res["explanation"]["lines"]
