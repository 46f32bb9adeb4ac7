"""HD-map ground truth: rasterise divider / ped_crossing / boundary polylines into ego patches.

Uses the same engine (index, transform, drawing) as the SD priors, so SD and HD rasters of a pose are
pixel-aligned by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import HDMapError
from . import engine
from .grid import PatchGrid, positive_int
from .lineset import LineSet, cached_lineset
from .poses import as_poses, far_pose_mask, warn_far

#: HD ground-truth classes in channel order
HD_CLASSES = ("divider", "ped_crossing", "boundary")


@dataclass(frozen=True)
class HDRaster:
    """HD rasters with extras, returned by :func:`rasterize_hdmap` when ``instances`` or ``directions``.

    ``semantic``: (N, 3, H, W) uint8 0/1 in :data:`HD_CLASSES` order. ``instances``: (N, 3, H, W) int32
    instance ids or ``None``. ``directions``: (N, n_direction_classes + 1, H, W) uint8 or ``None``.
    """

    semantic: np.ndarray
    instances: np.ndarray | None = None
    directions: np.ndarray | None = None


def hd_lineset(hdmap: Any) -> LineSet:
    """The line set of an HD map (label = class index in :data:`HD_CLASSES`), built once per map object.

    ``line`` numbers the polylines class by class (all dividers, then crossings, then boundaries).
    """
    class_lines = getattr(hdmap, "class_lines", None)
    if not isinstance(class_lines, dict):
        raise HDMapError("the HD map has no class_lines dict (divider, ped_crossing, boundary -> polylines)")
    token = (id(class_lines), tuple(len(class_lines.get(name, ())) for name in HD_CLASSES))

    def build() -> LineSet:
        lines: list[np.ndarray] = []
        labels: list[int] = []
        for label, name in enumerate(HD_CLASSES):
            for polyline in class_lines.get(name, ()):
                array = np.asarray(polyline, dtype=np.float64)
                if array.ndim != 2 or array.shape[1] < 2:
                    raise HDMapError(f"HD map {name} polylines must be (K, 2) arrays; got shape {array.shape}")
                lines.append(array[:, :2])
                labels.append(label)
        return LineSet.build(lines, labels)

    return cached_lineset(hdmap, token, build)


def rasterize_hdmap(
    hdmap: Any,
    poses: Any,
    range_m: Sequence[float] = (120, 60),
    resolution: float = 0.3,
    thickness_px: int = 5,
    thickness_m: float | None = None,
    instances: bool = False,
    directions: bool = False,
    n_direction_classes: int = 36,
) -> np.ndarray | HDRaster:
    """Rasterise an HD map's ground-truth classes into one ego patch per pose.

    ``hdmap``: any object with ``class_lines`` = {"divider", "ped_crossing", "boundary": list of (K, 2)
    city-frame polylines in metres; closed outlines repeat their first point} (a missing class counts as
    empty) and optionally ``bounds`` (xmin, ymin, xmax, ymax). ``poses``, ``range_m``, ``resolution``,
    ``thickness_px`` / ``thickness_m`` and the (N, C, H, W) layout are those of
    :func:`sdprior.raster.sd.rasterize`.

    Returns the (N, 3, H, W) uint8 0/1 semantic raster (channels :data:`HD_CLASSES`) alone, or, when
    ``instances`` or ``directions`` is set, an :class:`HDRaster` with:

    - ``instances``: (N, 3, H, W) int32; 0 background, 1..k numbering the polylines of each class that
      reach the patch, in map order (where two instances overlap the later one wins).
    - ``directions``: (N, n_direction_classes + 1, H, W) uint8, HDMapNet-style: channel 0 is background
      (1 where no class is drawn); channel k + 1 is 1 where a segment of any class has ego-frame heading
      class k (class k centred on k·360/n degrees CCW from forward). Both the segment's heading and the
      opposite heading are marked, so a line pixel is lit in two direction channels.

    Poses outside ``hdmap.bounds`` (else the lines' bounds) grown by the patch half-diagonal trigger one
    :class:`~sdprior.raster.poses.FarPoseWarning`; their rasters are empty.
    """
    grid = PatchGrid.make(range_m, resolution)
    thickness = grid.thickness(thickness_px, thickness_m)
    if directions:
        n_direction_classes = positive_int("n_direction_classes", n_direction_classes)
    poses = as_poses(poses)
    lineset = hd_lineset(hdmap)
    bounds = getattr(hdmap, "bounds", None)
    bounds = tuple(float(v) for v in bounds) if bounds is not None else lineset.bounds
    far = np.zeros(len(poses), dtype=bool)
    if bounds is not None:
        grow = grid.half_diagonal
        far_box = (bounds[0] - grow, bounds[1] - grow, bounds[2] + grow, bounds[3] + grow)
        far = far_pose_mask(poses, far_box)
        if far.any():
            warn_far(far, "the HD map", far_box)
    near = np.flatnonzero(~far)
    drawn = poses[near]

    n, n_classes = len(poses), len(HD_CLASSES)
    height, width = grid.shape
    selection = engine.select(lineset, drawn, grid, thickness)
    rows = near[selection.sample]
    labels = lineset.label[selection.piece]
    semantic = np.zeros((n, n_classes, height, width), dtype=np.uint8)
    engine.draw(semantic.reshape(n * n_classes, height, width), rows * n_classes + labels, selection.pixels, thickness)
    if not (instances or directions):
        return semantic

    instance_mask = None
    if instances:
        instance_mask = np.zeros((n, n_classes, height, width), dtype=np.int32)
        plane = rows * n_classes + labels
        ids = _instance_ids(plane, lineset.line[selection.piece])
        engine.draw(instance_mask.reshape(n * n_classes, height, width), plane, selection.pixels, thickness, ids)

    direction_mask = None
    if directions:
        n_dir = int(n_direction_classes) + 1
        direction_mask = np.zeros((n, n_dir, height, width), dtype=np.uint8)
        sample, classes, pixels = engine.both_direction_planes(lineset, selection, drawn, n_dir - 1)
        engine.draw(
            direction_mask.reshape(n * n_dir, height, width), near[sample] * n_dir + classes + 1, pixels, thickness
        )
        direction_mask[:, 0] = semantic.max(axis=1) == 0
    return HDRaster(semantic, instance_mask, direction_mask)


def _instance_ids(plane: np.ndarray, line: np.ndarray) -> np.ndarray:
    """1-based rank of each piece's polyline among the distinct polylines of its (sample, class) plane."""
    if len(line) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = plane.astype(np.int64) * (int(line.max()) + 1) + line
    unique, inverse = np.unique(keys, return_inverse=True)
    unique_plane = unique // (int(line.max()) + 1)
    first_of_plane = np.searchsorted(unique_plane, unique_plane, side="left")
    rank = np.arange(len(unique)) - first_of_plane + 1
    return rank[inverse].astype(np.int64)
