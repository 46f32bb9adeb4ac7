"""The one check of ego poses every module uses: (N, 3) finite float64 city x, y (metres), yaw (degrees)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from ..errors import PoseError

#: The largest |yaw| (degrees) a pose may have. A yaw means the same modulo 360, but real headings stay within a
#: few turns of zero: the dataset readers give ±180, and headings unwrapped along a long drive reach thousands of
#: degrees at most. A million degrees (~2800 turns) is far beyond that, so a larger yaw is a units slip or a
#: wrong column (milli-degrees, a timestamp, a coordinate), never a heading; and from ~1e16 degrees on, float64
#: no longer resolves a degree, so the pose's direction (cos/sin of it) would be noise rather than an error.
MAX_ABS_YAW_DEG = 1e6


def yaw_error(yaw: float) -> str | None:
    """Why ``yaw`` (degrees) is no pose yaw (``"yaw ... is not finite"``, ``"yaw ... is out of range ..."``), or
    ``None`` when it is one (finite, ``|yaw| <= MAX_ABS_YAW_DEG``)."""
    yaw = float(yaw)
    if not math.isfinite(yaw):
        return f"yaw {yaw!r} is not finite"
    if abs(yaw) > MAX_ABS_YAW_DEG:
        return (
            f"yaw {yaw!r} degrees is out of range (|yaw| <= {MAX_ABS_YAW_DEG:,.0f}; "
            "a larger value is a units slip or a wrong column, not a heading)"
        )
    return None


def as_poses(poses: npt.ArrayLike, name: str = "poses") -> np.ndarray:
    """``poses`` as a (N, 3) float64 array; a single (3,) pose becomes (1, 3).

    Accepts anything ``np.asarray`` understands (lists, arrays, CPU torch tensors). Raises
    :class:`PoseError` for a wrong shape, for NaN/inf values or for a yaw beyond ``MAX_ABS_YAW_DEG`` (naming the
    first offending row);
    ``name`` is how messages call the argument (a file name, ``poses``...).
    """
    try:
        array = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise PoseError(f"{name} must be numbers: an (N, 3) array of city x, y (metres) and yaw (degrees)") from None
    if array.ndim == 1 and array.shape[0] == 3:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 3:
        raise PoseError(
            f"{name} must have shape (N, 3) (city x, y in metres, yaw in degrees) or (3,); got shape {array.shape}"
        )
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        more = f" (and {len(rows) - 1} more)" if len(rows) > 1 else ""
        row = "pose row" if name == "poses" else f"{name}: row"
        raise PoseError(f"{row} {rows[0]} is not finite: {array[rows[0]].tolist()}{more}")
    far = np.flatnonzero(np.abs(array[:, 2]) > MAX_ABS_YAW_DEG)
    if far.size:
        more = f" (and {len(far) - 1} more)" if len(far) > 1 else ""
        row = "pose row" if name == "poses" else f"{name}: row"
        raise PoseError(f"{row} {far[0]}{more}: {yaw_error(float(array[far[0], 2]))}")
    return array


def as_sample_indices(sample_indices: npt.ArrayLike | None, n: int) -> np.ndarray:
    """Global sample index of each pose row: ``arange(n)`` by default, else a (n,) array of ints >= 0."""
    if sample_indices is None:
        return np.arange(n, dtype=np.int64)
    indices = np.asarray(sample_indices)
    if indices.shape != (n,):
        raise PoseError(f"sample_indices must have shape ({n},), one per pose; got shape {indices.shape}")
    if n and (not np.issubdtype(indices.dtype, np.integer) or indices.min() < 0):
        raise PoseError("sample_indices must be non-negative integers")
    return indices.astype(np.int64)
