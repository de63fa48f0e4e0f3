from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from protocols.quaternion import euler_to_quaternion, quaternion_to_euler

angle = st.floats(-1.5, 1.5)


def test_pure_pitch_form():
    theta = 0.7
    assert euler_to_quaternion(0.0, 0.0, theta) == pytest.approx((math.cos(theta / 2), 0, 0, math.sin(theta / 2)))


@given(angle, angle, angle)
def test_matches_scipy_intrinsic_zyx(phi, psi, theta):
    x, y, z, w = Rotation.from_euler("ZYX", [theta, psi, phi]).as_quat()
    q = np.array(euler_to_quaternion(phi, psi, theta))
    ref = np.array([w, x, y, z])
    assert min(np.max(np.abs(q - ref)), np.max(np.abs(q + ref))) < 1e-12


@given(angle, angle, angle)
def test_round_trip(phi, psi, theta):
    assert quaternion_to_euler(euler_to_quaternion(phi, psi, theta)) == pytest.approx((phi, psi, theta), abs=1e-9)


def test_rejects_zero_and_nan():
    with pytest.raises(ValueError):
        quaternion_to_euler((0, 0, 0, 0))
    with pytest.raises(ValueError):
        quaternion_to_euler((math.nan, 0, 0, 1))
