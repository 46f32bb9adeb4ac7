"""Quaternion <-> yaw for ego poses. Quaternions are [w, x, y, z] (scalar first, as nuScenes and AV2).

Hand-written (three lines of algebra each) because the project has no rotation library dependency.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def yaw_deg_from_quaternion(q: npt.ArrayLike) -> np.ndarray:
    """Yaw in degrees, counter-clockwise from +x, of rotation quaternions ``q`` (..., 4) = [w, x, y, z].

    The yaw is the heading of the rotated x axis projected on the x-y plane, i.e. ``atan2`` of the first
    column of the rotation matrix (the nuScenes devkit's ``quaternion_yaw``). Pitch and roll do not
    change it. The quaternion need not be unit length: the column is computed as ``|q|^2`` times the unit
    one, and ``atan2`` ignores the common factor. Result in (-180, 180].
    """
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    # first column of the rotation matrix of q, times |q|^2
    axis_x = w * w + x * x - y * y - z * z
    axis_y = 2.0 * (x * y + w * z)
    return np.degrees(np.arctan2(axis_y, axis_x))


def quaternion_from_yaw(yaw_deg: npt.ArrayLike) -> np.ndarray:
    """Unit quaternions [w, x, y, z] (..., 4) of rotations by ``yaw_deg`` degrees about +z (CCW)."""
    half = np.radians(np.asarray(yaw_deg, dtype=np.float64)) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def quaternion_norms(q: npt.ArrayLike) -> np.ndarray:
    """Euclidean norms of quaternions (..., 4)."""
    return np.linalg.norm(np.asarray(q, dtype=np.float64), axis=-1)
