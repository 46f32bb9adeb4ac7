"""Ego poses along an HD map's lane centre lines: how one log map becomes thousands of training patches."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..grid import non_negative_float, positive_float
from .model import HDMap


def sample_lane_poses(
    hdmap: HDMap,
    spacing_m: float = 5.0,
    seed: int = 0,
    jitter_m: float = 0.0,
    lane_types: Iterable[str] | None = None,
) -> np.ndarray:
    """Poses (N, 3) — city x, city y (metres), yaw (degrees CCW from east) — along the lane centre lines.

    On each centre line, in map order, poses lie every ``spacing_m`` metres of arc length from a random
    start offset in [0, ``spacing_m``) (one offset per lane, drawn from ``seed``); the yaw is the
    heading of the centre-line segment the pose lies on (driving direction). ``jitter_m`` > 0 adds
    isotropic Gaussian noise of that standard deviation (metres) to x and y, the yaw is kept.
    ``lane_types`` keeps only centre lines of those types (e.g. ``{"VEHICLE", "BUS"}``).
    The result depends only on the map, the arguments and ``seed``. Bad ``spacing_m`` / ``jitter_m``:
    :class:`~sdprior.errors.ConfigError`.
    """
    spacing_m = positive_float("spacing_m", spacing_m)
    jitter_m = non_negative_float("jitter_m", jitter_m)
    wanted = set(lane_types) if lane_types is not None else None
    rng = np.random.default_rng(seed)
    out = []
    for line, kind in zip(hdmap.lane_centerlines, hdmap.lane_types):
        if wanted is not None and kind not in wanted:
            continue
        # one draw for every kept lane, so later lanes do not depend on earlier lengths
        offset = rng.uniform(0.0, spacing_m)
        poses = _poses_along(np.asarray(line, dtype=np.float64), offset, spacing_m)
        if len(poses):
            out.append(poses)
    poses = np.concatenate(out) if out else np.empty((0, 3))
    if jitter_m > 0 and len(poses):
        poses[:, :2] += rng.normal(0.0, jitter_m, size=(len(poses), 2))
    return poses


def _poses_along(line: np.ndarray, offset: float, spacing: float) -> np.ndarray:
    seg = np.diff(line, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    ok = seg_len > 1e-9
    if not ok.any():
        return np.empty((0, 3))
    starts, seg, seg_len = line[:-1][ok], seg[ok], seg_len[ok]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.arange(offset, cum[-1], spacing)
    if s.size == 0:
        return np.empty((0, 3))
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = ((s - cum[idx]) / seg_len[idx])[:, None]
    xy = starts[idx] + t * seg[idx]
    yaw = np.degrees(np.arctan2(seg[idx, 1], seg[idx, 0]))
    return np.column_stack([xy, yaw])
