"""Yaw from quaternions [w, x, y, z], checked against rotation matrices built independently."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.poses.quaternion import quaternion_from_yaw, yaw_deg_from_quaternion

angles = st.floats(-179.0, 179.0, allow_nan=False)
tilts = st.floats(-20.0, 20.0, allow_nan=False)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Textbook rotation matrix of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_zyx_matrix(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll), angles in degrees."""
    a, b, c = np.radians([yaw, pitch, roll])
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rx = np.array([[1, 0, 0], [0, math.cos(c), -math.sin(c)], [0, math.sin(c), math.cos(c)]])
    return rz @ ry @ rx


def quaternion_of_matrix(r: np.ndarray) -> np.ndarray:
    """[w, x, y, z] of a rotation matrix whose trace is > -1 (w > 0)."""
    w = math.sqrt(max(0.0, 1 + np.trace(r))) / 2
    return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])


def angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


@settings(max_examples=60, deadline=None)
@given(angles)
def test_yaw_round_trip(yaw):
    assert angle_diff(yaw_deg_from_quaternion(quaternion_from_yaw(yaw)), yaw) < 1e-9
    assert np.isclose(np.linalg.norm(quaternion_from_yaw(yaw)), 1.0)


@settings(max_examples=60, deadline=None)
@given(angles, tilts, tilts)
def test_yaw_is_heading_of_rotated_x_axis_despite_pitch_and_roll(yaw, pitch, roll):
    r = euler_zyx_matrix(yaw, pitch, roll)
    q = quaternion_of_matrix(r)
    heading = math.degrees(math.atan2(*(rotation_matrix(q) @ [1.0, 0.0, 0.0])[1::-1]))
    assert angle_diff(yaw_deg_from_quaternion(q), heading) < 1e-7
    assert angle_diff(yaw_deg_from_quaternion(q), yaw) < 1e-7


@settings(max_examples=40, deadline=None)
@given(angles, st.floats(0.01, 100.0), st.sampled_from([1.0, -1.0]))
def test_yaw_ignores_scale_and_sign_of_the_quaternion(yaw, scale, sign):
    q = quaternion_from_yaw(yaw)
    assert angle_diff(yaw_deg_from_quaternion(sign * scale * q), yaw) < 1e-9


def test_vectorised_over_leading_axes():
    yaws = np.linspace(-170, 170, 12).reshape(3, 4)
    q = quaternion_from_yaw(yaws)
    assert q.shape == (3, 4, 4)
    np.testing.assert_allclose(yaw_deg_from_quaternion(q), yaws, atol=1e-9)
    # counter-clockwise from +x: a quarter turn left points the x axis north
    assert np.isclose(yaw_deg_from_quaternion([math.sqrt(0.5), 0, 0, math.sqrt(0.5)]), 90.0)
