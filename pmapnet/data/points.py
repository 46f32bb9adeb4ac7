"""LiDAR points for the model: the part of a cloud on the ego grid and the cap on its size.

A sample's points come from :meth:`sdprior.cache.CacheDataset.read_points`: (N, 5) float32 x, y, z,
intensity, dt in the sample's ego frame (x forward, y left, z up, metres; dt seconds >= 0).

- :func:`crop_to_grid`: only the points whose (x, y) falls on the model's grid are kept (the encoder
  would drop the others anyway; cropping first means the cap is spent on points the model sees).
- :func:`cap_points`: a cloud larger than ``max_points`` (``data.max_points``; P-MapNet: 81,920) keeps a
  **seeded uniform subsample** of ``max_points`` of its points, in their original order: every point has
  the same chance, whichever sweep it is from, so the sweeps keep their proportions (in expectation) and
  the density stays uniform over the patch. P-MapNet keeps the first 81,920 instead, which cuts the older
  sweeps first (and, within a sweep, whatever the file stores last). The draw depends only on (seed,
  epoch, sample index): the same in every worker and process, fresh each epoch.
"""

from __future__ import annotations

import numpy as np

from sdprior.grid import EgoGrid

from ..errors import DataError

#: channels of a point: x, y, z, intensity, dt
POINT_CHANNELS = 5


def check_points(points: object, what: str) -> np.ndarray:
    """``points`` as a C-contiguous (N, 5) float32 array (one-line DataError naming ``what`` otherwise)."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != POINT_CHANNELS or not np.issubdtype(array.dtype, np.floating):
        raise DataError(
            f"{what}: points must be (N, {POINT_CHANNELS}) float (x, y, z, intensity, dt); got "
            f"{tuple(array.shape)} {array.dtype}"
        )
    return np.ascontiguousarray(array, dtype=np.float32)


def crop_to_grid(points: np.ndarray, grid: EgoGrid) -> np.ndarray:
    """The points (N, 5) whose (x, y) lies on ``grid`` (-X/2 <= x < X/2, -Y/2 <= y < Y/2, metres)."""
    half_x, half_y = grid.range_x / 2, grid.range_y / 2
    x, y = points[:, 0], points[:, 1]
    inside = (x >= -half_x) & (x < half_x) & (y >= -half_y) & (y < half_y)
    return points if bool(inside.all()) else points[inside]


def cap_points(points: np.ndarray, max_points: int, seed: int, epoch: int, index: int) -> np.ndarray:
    """At most ``max_points`` of ``points`` (0: no cap): a uniform subsample without replacement drawn
    from (``seed``, ``epoch``, ``index``), in the original order (see the module docstring)."""
    n = int(points.shape[0])
    if max_points <= 0 or n <= max_points:
        return points
    rng = np.random.default_rng([int(seed), int(epoch), int(index)])
    # the k smallest of n i.i.d. uniform keys are a uniform random k-subset: O(n) with argpartition, several
    # times cheaper than Generator.choice(replace=False), which permutes all n; a mask keeps the order
    keys = rng.random(n)
    keep = np.zeros(n, dtype=bool)
    keep[np.argpartition(keys, int(max_points) - 1)[: int(max_points)]] = True
    return points[keep]
