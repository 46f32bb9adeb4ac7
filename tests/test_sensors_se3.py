"""SE(3) helpers: invariants of rotations from quaternions, inverses and composition (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.errors import DatasetError
from sdprior.poses.quaternion import quaternion_from_yaw, yaw_deg_from_quaternion
from sdprior.sensors.se3 import compose, rotation_from_quaternion, se3_from_quaternion, se3_inverse, transform_points

finite = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 0.1)
translations = st.tuples(*(st.floats(-500.0, 500.0, allow_nan=False),) * 3)
transforms = st.builds(se3_from_quaternion, quaternions, translations)
points = st.lists(st.tuples(*(st.floats(-100.0, 100.0, allow_nan=False),) * 3), min_size=1, max_size=8)


@settings(max_examples=60, deadline=None)
@given(quaternions)
def test_rotations_are_proper_and_sign_free(q):
    rot = rotation_from_quaternion(q)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(rotation_from_quaternion(-np.asarray(q)), rot, atol=1e-12)
    np.testing.assert_allclose(rotation_from_quaternion(3.0 * np.asarray(q)), rot, atol=1e-12)
    # the same convention as the pose readers: the heading of the rotated x axis is the quaternion's yaw
    if np.hypot(rot[0, 0], rot[1, 0]) > 0.1:  # (a vertical x axis has no heading)
        gap = np.degrees(np.arctan2(rot[1, 0], rot[0, 0])) - yaw_deg_from_quaternion(q)
        assert (gap + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(transforms, transforms, transforms, points)
def test_composition_and_inverse(a, b, c, pts):
    p = np.asarray(pts)
    np.testing.assert_allclose(compose(a, se3_inverse(a)), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(compose(se3_inverse(a), a), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(compose(compose(a, b), c), compose(a, compose(b, c)), atol=1e-6)
    np.testing.assert_allclose(se3_inverse(compose(a, b)), compose(se3_inverse(b), se3_inverse(a)), atol=1e-6)
    np.testing.assert_allclose(
        transform_points(compose(a, b), p), transform_points(a, transform_points(b, p)), atol=1e-6
    )
    # rigid: distances between points are kept
    moved = transform_points(a, p)
    np.testing.assert_allclose(np.linalg.norm(moved - moved[0], axis=1), np.linalg.norm(p - p[0], axis=1), atol=1e-6)


def test_known_rotation_about_z():
    t = se3_from_quaternion(quaternion_from_yaw(90.0), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(transform_points(t, [[1.0, 0.0, 0.0]]), [[1.0, 3.0, 3.0]], atol=1e-12)


def test_zero_quaternion_is_refused():
    with pytest.raises(DatasetError, match="zero or not finite"):
        rotation_from_quaternion([0.0, 0.0, 0.0, 0.0])
