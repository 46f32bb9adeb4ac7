"""Ego poses for rasterisation: city -> ego transform, far-pose warnings, seeded poses along lines.

A pose is (x, y, yaw_deg): city-frame position in metres (x east, y north) and heading in degrees
counter-clockwise from east. Poses are (N, 3) float64 arrays, checked by
:func:`sdprior.poses.check.as_poses`; misalignment noise is :class:`sdprior.grid.PoseNoise`.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import PoseError


class FarPoseWarning(UserWarning):
    """Some poses lie outside the area an SD/HD map covers; their rasters are empty."""


def city_to_ego(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """City-frame points (..., P, 2) -> ego frame of the matching poses (P, 3): x forward, y left, metres.

    ``points[..., k, :]`` is transformed with ``poses[k]``: translate by -(x, y), rotate by -yaw.
    """
    yaw = np.radians(poses[:, 2])
    cos, sin = np.cos(yaw), np.sin(yaw)
    dx = points[..., 0] - poses[:, 0]
    dy = points[..., 1] - poses[:, 1]
    return np.stack((cos * dx + sin * dy, -sin * dx + cos * dy), axis=-1)


def far_pose_mask(poses: np.ndarray, box: tuple[float, float, float, float] | None) -> np.ndarray:
    """(N,) bool: poses whose position lies outside ``box`` (xmin, ymin, xmax, ymax); none if no box."""
    if box is None:
        return np.zeros(len(poses), dtype=bool)
    xmin, ymin, xmax, ymax = box
    x, y = poses[:, 0], poses[:, 1]
    return (x < xmin) | (x > xmax) | (y < ymin) | (y > ymax)


def warn_far(far: np.ndarray, what: str, box: tuple[float, float, float, float]) -> None:
    """One warning for all far poses of a call (``what`` names the map)."""
    rows = np.flatnonzero(far)
    if len(rows) == 0:
        return
    shown = ", ".join(str(r) for r in rows[:5]) + (", ..." if len(rows) > 5 else "")
    warnings.warn(
        f"{len(rows)} of {len(far)} poses lie outside {what} "
        f"(x {box[0]:.0f}..{box[2]:.0f}, y {box[1]:.0f}..{box[3]:.0f} m); their rasters are empty (rows {shown})",
        FarPoseWarning,
        stacklevel=3,
    )


def poses_along_lines(
    lines: list[np.ndarray], n: int, seed: int = 0, yaw_noise_deg: float = 5.0, both_directions: bool = True
) -> np.ndarray:
    """``n`` seeded poses (N, 3) on ``lines`` (city-frame (K, 2) arrays), e.g. to preview or benchmark.

    Positions are uniform along the total line length; yaw is the local line heading (degrees CCW from
    east), turned by 180° for a random half when ``both_directions``, plus Gaussian noise of standard
    deviation ``yaw_noise_deg``.
    """
    starts = np.concatenate([line[:-1] for line in lines if len(line) >= 2])
    ends = np.concatenate([line[1:] for line in lines if len(line) >= 2])
    length = np.hypot(*(ends - starts).T)
    if len(length) == 0 or length.sum() == 0:
        raise PoseError("cannot place poses on lines of zero total length")
    rng = np.random.default_rng(seed)
    segment = rng.choice(len(length), size=n, p=length / length.sum())
    t = rng.random(n)[:, None]
    position = starts[segment] + t * (ends[segment] - starts[segment])
    delta = ends[segment] - starts[segment]
    yaw = np.degrees(np.arctan2(delta[:, 1], delta[:, 0]))
    if both_directions:
        yaw += 180.0 * rng.integers(0, 2, n)
    yaw = (yaw + rng.normal(0.0, yaw_noise_deg, n) + 180.0) % 360.0 - 180.0
    return np.column_stack((position, yaw))
