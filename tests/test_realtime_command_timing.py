"""The realtime plant flies each command from its arrival: a command-path delay shows in the
vehicle, and the recording's own account of when each command acted re-flies offline to the
same trajectory. Timing varies between runs; what is asserted is the agreement with the
replay of each run's recorded offsets, never a timing figure."""

from __future__ import annotations

import numpy as np
import pytest

from hil.offline.replay import replay, replay_tolerance_rad
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.recording import read_recording

pytestmark = pytest.mark.timeout(300)

NOMINAL = """name = "nominal-1s"
[coupling]
inertia = false
kinematic = false
earth_rotation = false
[command]
pitch_rad = 1.0
[run]
duration_s = 1.0
rate_hz = 1000
"""


def _fly(tmp_path, free_udp_port, name: str, faults: str = "", timing: str = "arrival"):
    scenario = tmp_path / f"{name}.toml"
    scenario.write_text(NOMINAL + (f'[faults]\nspecs = ["{faults}"]\n' if faults else ""))
    out = tmp_path / f"{name}.mcap"
    res = run_rehearsal(Rehearsal(str(scenario), "mavlink", "realtime", "pd", str(out), free_udp_port, quiet=True,
                                  command_timing=timing))
    assert res["exit_status"]["plant"] == 0, res["plant"]
    run = read_recording(out)
    r = replay(run)
    assert r.max_angle_error_rad <= replay_tolerance_rad("mavlink")  # the plant did what its records say
    return run, res, r


def test_a_command_path_delay_changes_the_overshoot_by_what_the_replay_predicts(tmp_path, free_udp_port):
    base_run, base, base_replay = _fly(tmp_path, free_udp_port, "undelayed")
    slow_run, slow, slow_replay = _fly(tmp_path, free_udp_port, "delayed", "rx:delay=0.6ms")
    assert slow_run.run["command_timing"] == "arrival"
    d_base = np.median(base_run.actuations["delay_ns"][base_run.actuations["delay_ns"] >= 0])
    d_slow = np.median(slow_run.actuations["delay_ns"][slow_run.actuations["delay_ns"] >= 0])
    assert d_slow - d_base >= 0.5e6  # the 0.6 ms hold is in the actuation delay
    observed = slow["results"]["pd"]["pitch"]["overshoot"] - base["results"]["pd"]["pitch"]["overshoot"]
    predicted = slow_replay.metrics["pitch"]["overshoot"] - base_replay.metrics["pitch"]["overshoot"]
    assert abs(predicted) > 1e-4  # the delay (and the runs' own jitter) did move the vehicle
    assert observed == pytest.approx(predicted, rel=0.1, abs=1e-5)
    print(f"\n0.6 ms command-path delay: overshoot {base['results']['pd']['pitch']['overshoot']:.5f} -> "
          f"{slow['results']['pd']['pitch']['overshoot']:.5f} (replay predicts a change of {predicted:+.5f}); "
          f"actuation delay p50 {d_base / 1e3:.0f} -> {d_slow / 1e3:.0f} us")


def test_the_deadline_rule_is_kept_for_comparison_and_recorded(tmp_path, free_udp_port):
    run, _, _ = _fly(tmp_path, free_udp_port, "deadline", timing="deadline")
    assert run.run["command_timing"] == "deadline"
    acts = run.actuations
    assert np.all(acts["offset_ns"] == 0)  # every command flew its whole period from the deadline
