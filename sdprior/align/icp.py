"""Robust ICP of sampled SD points onto HD reference polylines (city frame, metres).

Each iteration pairs every transformed SD point with its nearest point on the reference lines
(:meth:`sdprior.geometry.SegmentIndex.nearest`), rejects pairs farther than ``max_distance_m``, then
either keeps the ``trim`` fraction of closest pairs (trimmed ICP) or down-weights large residuals
(Huber, threshold ``huber_m``), and re-fits the transform from the original points to their partners in closed form
(:func:`~sdprior.align.transform.fit_similarity`). It stops when the transform moves no point of
the region by more than ``tol_m``. Once a step moves points by less than :data:`FREEZE_STEP_M`, the
set of points used is frozen: re-trimming at every iteration can otherwise flip a few points in and
out for ever and keep the fit oscillating at the millimetre level.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, EmptyResultError
from ..geometry import SegmentIndex
from ..grid import non_negative_float, positive_float, positive_int
from .transform import FIT_KINDS, Similarity2D, fit_similarity

ROBUST_KINDS = ("trimmed", "huber")

#: step (metres) below which the inlier set stops changing
FREEZE_STEP_M = 0.01

#: defaults of the ICP options: share of closest pairs trimmed ICP keeps, Huber threshold (metres),
#: farthest pair used (metres)
DEFAULT_TRIM = 0.8
DEFAULT_HUBER_M = 1.0
DEFAULT_MAX_DISTANCE_M = 8.0


@dataclass(frozen=True)
class ICPResult:
    """The fitted transform and how the iterations went."""

    transform: Similarity2D
    iterations: int
    converged: bool
    inliers: int
    last_step_m: float = 0.0


def fit_icp(
    points: np.ndarray,
    reference: SegmentIndex,
    kind: str = "rigid",
    robust: str = "trimmed",
    trim: float = DEFAULT_TRIM,
    huber_m: float = DEFAULT_HUBER_M,
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
    max_iterations: int = 300,
    tol_m: float = 1e-5,
    pivot: tuple[float, float] | None = None,
) -> ICPResult:
    """Fit a ``kind`` transform (translation / rigid / similarity) taking ``points`` (N, 2) onto the
    lines of ``reference``. Bad argument values: :class:`~sdprior.errors.ConfigError` naming them;
    fewer than 3 pairs within ``max_distance_m``: :class:`~sdprior.errors.EmptyResultError`."""
    check_fit_options(kind=kind, robust=robust, trim=trim, huber_m=huber_m, max_distance_m=max_distance_m)
    max_iterations = positive_int("max_iterations", max_iterations)
    tol_m = positive_float("tol_m", tol_m)
    points = np.asarray(points, dtype=np.float64)
    if pivot is None:
        centre = points.mean(axis=0) if len(points) else np.zeros(2)
        pivot = (float(centre[0]), float(centre[1]))
    current = Similarity2D(pivot=pivot)
    if kind == "none" or len(points) < 3 or len(reference) == 0:
        return ICPResult(current, 0, True, 0)
    # the region's corners: convergence is judged on how far the transform moves them
    lo, hi = points.min(axis=0), points.max(axis=0)
    corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
    inliers, step, frozen = 0, np.inf, None
    for iteration in range(1, max_iterations + 1):
        partners, dist, _ = reference.nearest(current.apply(points))
        weights = np.ones(len(points))
        if frozen is not None:
            keep = frozen
        else:
            keep = dist <= max_distance_m
            if robust == "trimmed" and keep.sum() > 0:
                keep &= dist <= np.quantile(dist[keep], trim)
        if robust == "huber":
            weights = np.where(dist <= huber_m, 1.0, huber_m / np.maximum(dist, 1e-12))
        inliers = int(keep.sum())
        if inliers < 3:
            raise EmptyResultError(
                f"alignment failed: fewer than 3 SD points lie within {max_distance_m} m of the HD reference lines"
            )
        updated = fit_similarity(points[keep], partners[keep], kind, weights[keep], pivot)
        step = float(np.abs(updated.apply(corners) - current.apply(corners)).max())
        current = updated
        if step < tol_m:
            return ICPResult(current, iteration, True, inliers, step)
        if step < FREEZE_STEP_M and frozen is None:
            frozen = keep
    return ICPResult(current, max_iterations, False, inliers, step)


def check_fit_options(*, kind: str, robust: str, trim: float, huber_m: float, max_distance_m: float) -> None:
    """:class:`~sdprior.errors.ConfigError` naming the first bad value among the ICP options."""
    if kind not in FIT_KINDS:
        raise ConfigError(f"fit: unknown fit {kind!r}; use one of: {', '.join(FIT_KINDS)}")
    if robust not in ROBUST_KINDS:
        raise ConfigError(f"robust: unknown robust loss {robust!r}; use one of: {', '.join(ROBUST_KINDS)}")
    if not (isinstance(trim, numbers.Real) and 0 < trim <= 1):
        raise ConfigError(f"trim must be in (0, 1]; got {trim!r}")
    non_negative_float("huber_m", huber_m)
    non_negative_float("max_distance_m", max_distance_m)
