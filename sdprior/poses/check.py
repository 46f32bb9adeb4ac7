"""The one check of ego poses every module uses: (N, 3) finite float64 city x, y (metres), yaw (degrees)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..errors import PoseError


def as_poses(poses: npt.ArrayLike, name: str = "poses") -> np.ndarray:
    """``poses`` as a (N, 3) float64 array; a single (3,) pose becomes (1, 3).

    Accepts anything ``np.asarray`` understands (lists, arrays, CPU torch tensors). Raises
    :class:`PoseError` for a wrong shape or for NaN/inf values (naming the first offending row);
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
