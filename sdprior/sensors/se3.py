"""Rigid transforms (SE(3)) as 4x4 float64 matrices: from quaternions, inverse, composition, applied to points.

A matrix ``T_a_from_b`` maps homogeneous points of frame b into frame a: ``p_a = R p_b + t``. Quaternions
are [w, x, y, z] (scalar first, as nuScenes and Argoverse 2 store them). Hand-written (a few lines of
algebra) because sdprior's own dependencies have no rotation library (scipy comes only with pmapnet's
``model`` extra, and ``pip install sdprior`` must read sensors without it). Yaw-only helpers of the pose
readers: :mod:`sdprior.poses.quaternion`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..errors import DatasetError


def rotation_from_quaternion(q: npt.ArrayLike) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) = [w, x, y, z]; the quaternion is normalised
    first. :class:`DatasetError` for a zero or non-finite quaternion."""
    quat = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if not (np.isfinite(quat).all() and (norm > 1e-9).all()):
        raise DatasetError(f"a rotation quaternion is zero or not finite: {quat.tolist()}")
    w, x, y, z = np.moveaxis(quat / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def se3(rotation: npt.ArrayLike, translation: npt.ArrayLike) -> np.ndarray:
    """The 4x4 (or (..., 4, 4)) transform of a rotation (..., 3, 3) and a translation (..., 3), metres."""
    rot = np.asarray(rotation, dtype=np.float64)
    trans = np.asarray(translation, dtype=np.float64)
    shape = np.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
    out = np.zeros((*shape, 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def se3_from_quaternion(quaternion: npt.ArrayLike, translation: npt.ArrayLike) -> np.ndarray:
    """The transform(s) of quaternion(s) [w, x, y, z] and translation(s) [x, y, z] (metres)."""
    return se3(rotation_from_quaternion(quaternion), translation)


def se3_inverse(transform: npt.ArrayLike) -> np.ndarray:
    """The inverse of rigid transform(s) (..., 4, 4): ``[R^T, -R^T t]`` (exact, no general inversion)."""
    mat = np.asarray(transform, dtype=np.float64)
    rot_t = np.swapaxes(mat[..., :3, :3], -1, -2)
    return se3(rot_t, -np.einsum("...ij,...j->...i", rot_t, mat[..., :3, 3]))


def compose(*transforms: npt.ArrayLike) -> np.ndarray:
    """The product ``T1 @ T2 @ ...`` (apply the last one first)."""
    out = np.eye(4)
    for t in transforms:
        out = out @ np.asarray(t, dtype=np.float64)
    return out


def transform_points(transform: npt.ArrayLike, xyz: npt.ArrayLike) -> np.ndarray:
    """Points (N, 3) mapped by a 4x4 transform, float64."""
    mat = np.asarray(transform, dtype=np.float64)
    pts = np.asarray(xyz, dtype=np.float64)
    return pts @ mat[:3, :3].T + mat[:3, 3]
