"""Step metrics against python-control's step_info on known responses."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest

from logs.step_metrics import step_metrics

SYSTEMS = [
    ct.tf([1], [1, 0.8, 1]),  # underdamped
    ct.tf([25], [1, 3, 25]),  # lightly damped, fast
    ct.tf([2], [1, 3, 2]),  # overdamped: no overshoot
    ct.tf([16.97, 282.36], [1, 17.097, 323.27]),  # the paper's PD closed loop (with its zero)
    ct.tf([0.87], [0.5, 1]),  # first order, final value 0.87
]


@pytest.mark.parametrize("sys", SYSTEMS, ids=range(len(SYSTEMS)))
@pytest.mark.parametrize("command", [1.0, 2.5, -0.5])
def test_matches_step_info(sys, command):
    t = np.linspace(0, 30, 30001)
    _, y = ct.step_response(sys, t)
    y = command * np.asarray(y)
    info = ct.step_info(y / command, t)  # step_info wants the positive-going response
    m = step_metrics(t, y, command)
    assert m["rise_time_s"] == pytest.approx(info["RiseTime"], abs=1e-12)
    assert m["settling_time_s"] == pytest.approx(info["SettlingTime"], abs=1e-12)
    assert m["peak_time_s"] == pytest.approx(info["PeakTime"], abs=1e-12)
    assert 100.0 * m["overshoot_rel_final"] == pytest.approx(info["Overshoot"], rel=1e-9, abs=1e-9)
    final = info["SteadyStateValue"]
    assert m["sse"] == pytest.approx(abs(1.0 - final), abs=1e-12)
    assert m["overshoot"] == pytest.approx(info["Overshoot"] / 100.0 * final, rel=1e-9, abs=1e-12)


def test_zero_command_is_undefined():
    t = np.linspace(0, 1, 11)
    m = step_metrics(t, np.sin(t), 0.0)
    assert all(v is None for v in m.values())


def test_bad_input():
    with pytest.raises(ValueError):
        step_metrics([0.0], [0.0], 1.0)
    with pytest.raises(ValueError):
        step_metrics([0.0, 1.0], [0.0], 1.0)
