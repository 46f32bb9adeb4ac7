"""SD-map priors: rasterise an SD map's road centre lines into ego patches (P-MapNet's SD input)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from ..osm.categories import CATEGORIES
from ..settings import CHANNEL_MODES  # re-exported as sdprior.raster.CHANNEL_MODES
from . import engine
from .grid import PatchGrid, RasterConfigError, positive_float, positive_int
from .lineset import LineSet, cached_lineset
from .poses import apply_noise, as_poses, as_sample_indices, far_pose_mask, pose_noise, warn_far


def sd_lineset(sdmap: Any) -> LineSet:
    """The line set (pieces + spatial index) of an SD map, built once per map object.

    ``sdmap`` is an :class:`sdprior.store.SDMap` or any object with ``lines`` (list of (K, 2) city-frame
    arrays) and, optionally, ``line_category`` (per line; unknown categories count as ``special``).
    """
    gdf = getattr(sdmap, "gdf", None)
    token = (id(gdf), len(gdf) if gdf is not None else len(sdmap.lines), getattr(sdmap, "sha256", None))

    def build() -> LineSet:
        lines = sdmap.lines
        categories = getattr(sdmap, "line_category", None)
        if categories is None:
            labels = np.zeros(len(lines), dtype=np.int64)
        else:
            index = {name: i for i, name in enumerate(CATEGORIES)}
            labels = np.array([index.get(c, index["special"]) for c in categories], dtype=np.int64)
        return LineSet.build(lines, labels)

    return cached_lineset(sdmap, token, build)


def rasterize(
    sdmap: Any,
    poses: Any,
    range_m: Sequence[float] = (120, 60),
    resolution: float = 0.3,
    thickness_px: int = 5,
    thickness_m: float | None = None,
    channels: str = "skeleton",
    noise_xy_m: float = 0.0,
    noise_yaw_deg: float = 0.0,
    seed: int = 0,
    sample_indices: Any = None,
    n_direction_classes: int = 36,
    max_distance_m: float = 10.0,
) -> np.ndarray:
    """Rasterise ``sdmap``'s centre lines into one ego patch per pose.

    ``poses``: (N, 3) city-frame x, y (metres) and yaw (degrees CCW from east), or one (3,) pose.
    ``range_m=(X, Y)``: patch length forward and width sideways (metres); ``resolution`` metres/pixel.
    Returns (N, C, H, W), H = Y/resolution rows (row grows to the ego's left, +y), W = X/resolution
    columns (column grows forward, +x); pixel (i, j) is centred at ego ((j+0.5)·r - X/2, (i+0.5)·r - Y/2).

    ``channels``:

    - ``"skeleton"``: uint8, C = 1, 1 on every road line, 0 elsewhere.
    - ``"category"``: uint8, C = 4, one 0/1 plane per category in ``CATEGORIES`` order
      (road, link, special, service).
    - ``"direction"``: uint8, C = ``n_direction_classes``; plane k is 1 where a line runs at ego-frame
      heading class k (class k is centred on k·360/n degrees CCW from forward, rounding to the nearest).
      OSM way direction is arbitrary, so each line is marked in both its heading and heading + 180°
      classes (as HDMapNet does for its ground truth): a line pixel is lit in two planes (more where lines
      cross). There is no background plane.
    - ``"distance"``: **float32**, C = 1: distance in metres from each pixel centre to the nearest SD
      centre line, truncated at ``max_distance_m`` (a soft prior; lines outside the patch but within
      ``max_distance_m`` count). Computed by an exact Euclidean distance transform of the 1-pixel
      skeleton, so it is accurate to about half a pixel; the thickness is not used.

    Lines are drawn with OpenCV thickness ``thickness_px`` (P-MapNet: 5), or ``thickness_m`` metres when
    given (rounded to whole pixels, at least 1), sub-pixel accurate (end points in 1/256 px). As in
    P-MapNet, the thickness is OpenCV's: an odd thickness t covers about t + 1 pixels across, and the round
    joints OpenCV draws at piece ends are centred on whole pixels (up to one pixel of bulge there).

    Misalignment augmentation (simulates GPS error and OSM misregistration): when ``noise_xy_m`` or
    ``noise_yaw_deg`` is non-zero each pose is perturbed before drawing by an ego-frame offset drawn from
    an isotropic 2-D Gaussian of standard deviation ``noise_xy_m`` metres and a yaw offset of standard
    deviation ``noise_yaw_deg`` degrees. Row r's noise comes from ``np.random.default_rng([seed,
    sample_indices[r]])``, so a sample's noise depends only on (seed, its global index), not on the batch;
    ``sample_indices`` defaults to ``arange(N)``.

    The map's spatial index is built on first use and cached on the map object. Poses outside
    ``sdmap.clip_bounds`` (when the store records it), else outside the lines' bounds grown by the patch
    half-diagonal, trigger one :class:`~sdprior.raster.poses.FarPoseWarning` per call; their rasters are
    empty (distance mode: ``max_distance_m`` everywhere). Invalid poses raise
    :class:`~sdprior.errors.PoseError`, invalid settings :class:`~sdprior.raster.grid.RasterConfigError`.
    """
    grid = PatchGrid.make(range_m, resolution)
    thickness = grid.thickness(thickness_px, thickness_m)
    if channels not in CHANNEL_MODES:
        raise RasterConfigError(f"unknown channels mode {channels!r}; use one of: {', '.join(CHANNEL_MODES)}")
    if channels == "direction":
        n_direction_classes = positive_int("n_direction_classes", n_direction_classes)
    if channels == "distance":
        max_distance_m = positive_float("max_distance_m", max_distance_m)
    poses = as_poses(poses)
    indices = as_sample_indices(sample_indices, len(poses))
    lineset = sd_lineset(sdmap)

    far_box = getattr(sdmap, "clip_bounds", None)
    what = "the SD map's clip box"
    if far_box is None and lineset.bounds is not None:
        grow = grid.half_diagonal + (max_distance_m if channels == "distance" else 0.0)
        xmin, ymin, xmax, ymax = lineset.bounds
        far_box, what = (xmin - grow, ymin - grow, xmax + grow, ymax + grow), "the SD map's lines"
    far = far_pose_mask(poses, far_box)
    if far.any():
        warn_far(far, what, far_box)
    drawn = apply_noise(poses, pose_noise(len(poses), noise_xy_m, noise_yaw_deg, seed, indices))
    near = np.flatnonzero(~far)
    if len(near) < len(poses):
        drawn = drawn[near]

    height, width = grid.shape
    n = len(poses)
    if channels == "distance":
        return _distance(lineset, drawn, near, n, grid, max_distance_m)
    n_planes = {"skeleton": 1, "category": len(CATEGORIES), "direction": int(n_direction_classes)}[channels]
    out = np.zeros((n, n_planes, height, width), dtype=np.uint8)
    selection = engine.select(lineset, drawn, grid, thickness)
    rows = near[selection.sample]
    if channels == "skeleton":
        plane, pixels = rows, selection.pixels
    elif channels == "category":
        plane, pixels = rows * n_planes + lineset.label[selection.piece], selection.pixels
    else:
        sample, classes, pixels = engine.both_direction_planes(lineset, selection, drawn, n_planes)
        plane = near[sample] * n_planes + classes
    engine.draw(out.reshape(n * n_planes, height, width), plane, pixels, thickness)
    return out


def _distance(
    lineset: LineSet, drawn: np.ndarray, near: np.ndarray, n: int, grid: PatchGrid, max_distance_m: float
) -> np.ndarray:
    """(n, 1, H, W) float32 truncated distance (metres) to the nearest line; rows ``near`` are drawn."""
    height, width = grid.shape
    pad = int(math.ceil(max_distance_m / grid.resolution)) + 1
    out = np.full((n, 1, height, width), max_distance_m, dtype=np.float32)
    skeleton = np.zeros((len(drawn), height + 2 * pad, width + 2 * pad), dtype=np.uint8)
    selection = engine.select(lineset, drawn, grid, 1, pad_px=pad)
    engine.draw(skeleton, selection.sample, selection.pixels, 1)
    for k in np.unique(selection.sample).tolist():
        # distanceTransform measures the distance to the nearest zero pixel: the skeleton must be 0
        distance = cv2.distanceTransform(1 - skeleton[k], cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        crop = distance[pad : pad + height, pad : pad + width] * grid.resolution
        out[near[k], 0] = np.minimum(crop, max_distance_m)
    return out
