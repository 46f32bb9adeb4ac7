"""HD-map ground truth: rasterise divider / ped_crossing / boundary polylines into ego patches.

Uses the same engine (index, transform, drawing) as the SD priors, so SD and HD rasters of a pose are
pixel-aligned by construction.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .. import settings
from ..classes import CLASSES, N_CLASSES
from ..errors import ConfigError, HDMapError
from ..geometry import SegmentIndex
from ..grid import EgoGrid, RasterSpec, positive_int
from ..poses.check import as_poses
from . import engine
from .maps import HDMapLike, cached_index
from .options import check_agrees, check_thickness_m, resolve_grid
from .poses import far_pose_mask, warn_far


@dataclass(frozen=True)
class HDRaster:
    """HD ground-truth rasters of N poses, as :func:`rasterize_hdmap` returns them.

    ``semantic``: (N, 3, H, W) uint8 0/1 in :data:`sdprior.classes.CLASSES` order. ``instances``:
    (N, 3, H, W) int32 instance ids, or ``None`` when not asked for. ``directions``:
    (N, n_direction_classes + 1, H, W) uint8, or ``None`` when not asked for.
    """

    semantic: np.ndarray
    instances: np.ndarray | None = None
    directions: np.ndarray | None = None


def hd_index(hdmap: HDMapLike) -> SegmentIndex:
    """The segment index of an HD map (label = class index in ``CLASSES``), built once per map object.

    ``line`` numbers the polylines class by class (all dividers, then crossings, then boundaries).
    """
    class_lines = getattr(hdmap, "class_lines", None)
    if not isinstance(class_lines, Mapping):
        raise HDMapError("the HD map has no class_lines dict (divider, ped_crossing, boundary -> polylines)")
    token = (id(class_lines), tuple(len(class_lines.get(name, ())) for name in CLASSES))

    def build() -> SegmentIndex:
        lines: list[np.ndarray] = []
        labels: list[int] = []
        for label, name in enumerate(CLASSES):
            for polyline in class_lines.get(name, ()):
                array = np.asarray(polyline, dtype=np.float64)
                if array.ndim != 2 or array.shape[1] < 2:
                    raise HDMapError(f"HD map {name} polylines must be (K, 2) arrays; got shape {array.shape}")
                lines.append(array[:, :2])
                labels.append(label)
        return SegmentIndex.build(lines, labels)

    return cached_index(hdmap, token, build)


def rasterize_hdmap(
    hdmap: HDMapLike | str | os.PathLike[str],
    poses: npt.ArrayLike,
    range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
    resolution: float = settings.DEFAULT_RESOLUTION_M,
    thickness_px: int = settings.DEFAULT_THICKNESS_PX,
    thickness_m: float | None = None,
    instances: bool = False,
    directions: bool = False,
    n_direction_classes: int = settings.N_DIRECTION_CLASSES,
    *,
    grid: EgoGrid | None = None,
    spec: RasterSpec | None = None,
) -> HDRaster:
    """Rasterise an HD map's ground-truth classes into one ego patch per pose; always an :class:`HDRaster`.

    ``hdmap``: an :class:`~sdprior.hdmap.HDMap` (any :class:`~sdprior.raster.maps.HDMapLike`), or an HD
    map source :func:`sdprior.load_hdmap` reads (nuScenes map-expansion JSON, AV2 log directory).
    ``poses``, ``range_m``, ``resolution``, ``thickness_px`` / ``thickness_m`` and the (N, C, H, W)
    layout are those of :func:`sdprior.rasterize`. Instead of the plain keywords, ``grid`` (an
    :class:`~sdprior.grid.EgoGrid`) or ``spec`` (a :class:`~sdprior.grid.RasterSpec`: its grid,
    thickness and direction classes; its SD channel mode is not used) may be given; contradicting
    values raise :class:`~sdprior.errors.ConfigError`.

    The result holds:

    - ``semantic``: (N, 3, H, W) uint8 0/1, channels :data:`sdprior.classes.CLASSES`.
    - ``instances`` (when ``instances``): (N, 3, H, W) int32; 0 background, 1..k numbering the
      polylines of each class that reach the patch, in map order (where two overlap the later one wins).
    - ``directions`` (when ``directions``): (N, n_direction_classes + 1, H, W) uint8, HDMapNet-style:
      channel 0 is background (1 where no class is drawn); channel k + 1 is 1 where a segment of any class
      has ego-frame heading class k (class k centred on k·360/n degrees CCW from forward). Both the
      segment's heading and the opposite heading are marked, so a line pixel is lit in two channels.

    Poses outside ``hdmap.bounds`` (else the lines' bounds) grown by the patch half-diagonal trigger one
    :class:`~sdprior.raster.poses.FarPoseWarning`; their rasters are empty.
    """
    job = _HDJob.prepare(
        hdmap,
        poses,
        _patch(grid, spec, range_m, resolution, thickness_px, thickness_m, n_direction_classes),
        directions,
    )
    if job.far_box is not None and job.far.any():
        warn_far(job.far, "the HD map", job.far_box)
    return job.draw(0, len(job.poses), instances, directions)


def rasterize_hdmap_batches(
    hdmap: HDMapLike | str | os.PathLike[str],
    poses: npt.ArrayLike,
    instances: bool = False,
    directions: bool = False,
    *,
    spec: RasterSpec | None = None,
    grid: EgoGrid | None = None,
    batch_size: int = 256,
) -> Iterator[tuple[slice, HDRaster]]:
    """:func:`rasterize_hdmap` of ``poses`` a batch of ``batch_size`` poses at a time: yields
    ``(rows, raster)``, each array of ``raster`` equal to that of ``rasterize_hdmap(...)`` at ``rows``
    (a slice of the pose rows; instance ids are numbered per sample, so batches do not change them).

    Everything is checked (the map read, the far-pose warning given once for all poses) when the
    function is called, before the first batch.
    """
    batch_size = positive_int("batch_size", batch_size)
    patch = _patch(
        grid,
        spec,
        settings.DEFAULT_RANGE_M,
        settings.DEFAULT_RESOLUTION_M,
        settings.DEFAULT_THICKNESS_PX,
        None,
        settings.N_DIRECTION_CLASSES,
    )
    job = _HDJob.prepare(hdmap, poses, patch, directions)
    if job.far_box is not None and job.far.any():
        warn_far(job.far, "the HD map", job.far_box)

    def batches() -> Iterator[tuple[slice, HDRaster]]:
        for start in range(0, len(job.poses), batch_size):
            stop = min(start + batch_size, len(job.poses))
            yield slice(start, stop), job.draw(start, stop, instances, directions)

    return batches()


@dataclass(frozen=True)
class _HDJob:
    """What :func:`rasterize_hdmap` draws: the grid, thickness, checked poses, the map's index, far poses."""

    grid: EgoGrid
    thickness: int
    n_direction_classes: int
    poses: np.ndarray
    index: SegmentIndex
    far: np.ndarray
    far_box: tuple[float, float, float, float] | None

    @classmethod
    def prepare(
        cls,
        hdmap: HDMapLike | str | os.PathLike[str],
        poses: npt.ArrayLike,
        patch: tuple[EgoGrid, int, int],
        directions: bool,
    ) -> _HDJob:
        grid, thickness, n_direction_classes = patch
        if directions:
            n_direction_classes = positive_int("n_direction_classes", n_direction_classes)
        pose_array = as_poses(poses)
        if isinstance(hdmap, (str, os.PathLike)):
            from ..hdmap import load_hdmap

            hdmap = load_hdmap(Path(hdmap))
        index = hd_index(hdmap)
        raw_bounds = getattr(hdmap, "bounds", None)
        bounds = index.bounds if raw_bounds is None else tuple(float(v) for v in raw_bounds)
        far = np.zeros(len(pose_array), dtype=bool)
        far_box = None
        if bounds is not None:
            grow = grid.half_diagonal
            far_box = (bounds[0] - grow, bounds[1] - grow, bounds[2] + grow, bounds[3] + grow)
            far = far_pose_mask(pose_array, far_box)
        return cls(grid, thickness, n_direction_classes, pose_array, index, far, far_box)

    def draw(self, start: int, stop: int, instances: bool, directions: bool) -> HDRaster:
        """The rasters of pose rows ``start:stop``."""
        grid, thickness, index = self.grid, self.thickness, self.index
        near = np.flatnonzero(~self.far[start:stop])
        drawn = self.poses[start:stop][near]
        n, n_classes = stop - start, N_CLASSES
        height, width = grid.shape
        selection = engine.select(index, drawn, grid, thickness)
        rows = near[selection.sample]
        plane = rows * n_classes + index.label[selection.piece]
        semantic = np.zeros((n, n_classes, height, width), dtype=np.uint8)
        engine.draw(semantic.reshape(n * n_classes, height, width), plane, selection.pixels, thickness)

        instance_ids = None
        if instances:
            instance_ids = np.zeros((n, n_classes, height, width), dtype=np.int32)
            ids = _instance_ids(plane, selection.piece, selection.pixels, index, grid, thickness)
            engine.draw(instance_ids.reshape(n * n_classes, height, width), plane, selection.pixels, thickness, ids)

        direction_mask = None
        if directions:
            n_dir = int(self.n_direction_classes) + 1
            direction_mask = np.zeros((n, n_dir, height, width), dtype=np.uint8)
            sample, classes, pixels = engine.both_direction_planes(index, selection, drawn, n_dir - 1)
            engine.draw(
                direction_mask.reshape(n * n_dir, height, width), near[sample] * n_dir + classes + 1, pixels, thickness
            )
            direction_mask[:, 0] = semantic.max(axis=1) == 0
        return HDRaster(semantic, instance_ids, direction_mask)


def _patch(
    grid: EgoGrid | None,
    spec: RasterSpec | None,
    range_m: Sequence[float],
    resolution: float,
    thickness_px: int,
    thickness_m: float | None,
    n_direction_classes: int,
) -> tuple[EgoGrid, int, int]:
    """(grid, thickness in pixels, direction classes) from ``spec``, ``grid`` or the plain keywords."""
    if spec is None:
        chosen = resolve_grid(grid, range_m, resolution)
        return chosen, chosen.thickness(thickness_px, thickness_m), n_direction_classes
    if not isinstance(spec, RasterSpec):
        raise ConfigError(f"spec must be a RasterSpec; got {type(spec).__name__}")
    if grid is not None and grid != spec.grid:
        raise ConfigError(f"grid {grid} conflicts with the grid of the spec given ({spec.grid}); give one of them")
    check_agrees(
        "spec",
        {
            "range_m": range_m,
            "resolution": resolution,
            "thickness_px": thickness_px,
            "n_direction_classes": n_direction_classes,
        },
        {
            "range_m": spec.grid.range_m,
            "resolution": spec.grid.resolution,
            "thickness_px": spec.thickness_px,
            "n_direction_classes": spec.n_direction_classes,
        },
    )
    check_thickness_m("spec", spec.grid, thickness_m, spec.thickness_px)
    return spec.grid, spec.thickness_px, spec.n_direction_classes


def _instance_ids(
    plane: np.ndarray, piece: np.ndarray, pixels: np.ndarray, index: SegmentIndex, grid: EgoGrid, thickness: int
) -> np.ndarray:
    """1-based instance id of each selected piece within its (sample, class) plane, in map order.

    One id per *visible run* of a polyline: consecutive pieces whose shared vertex lies on the canvas
    grown by thickness/2 + 1 px. A line that leaves the patch and comes back is two instances, as
    clipping it to the patch (HDMapNet) makes it; a closed ring whose first vertex is on the canvas
    joins its first and last runs. Vectorised over all pieces of a batch.
    """
    if len(piece) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((piece, plane))
    p, pl = piece[order], plane[order].astype(np.int64)
    line = index.line[p]
    start = pixels[order, 0].astype(np.float64) / (1 << engine.SHIFT) + 0.5  # (column, row), continuous
    grow = thickness / 2 + 1
    on_canvas = (
        (start[:, 0] >= -grow)
        & (start[:, 0] <= grid.width + grow)
        & (start[:, 1] >= -grow)
        & (start[:, 1] <= grid.height + grow)
    )
    chained = np.zeros(len(p), dtype=bool)
    chained[1:] = (pl[1:] == pl[:-1]) & (p[1:] == p[:-1] + 1) & (line[1:] == line[:-1]) & on_canvas[1:]
    run = np.cumsum(~chained) - 1
    first_piece = np.searchsorted(index.line, line, side="left")
    last_piece = np.searchsorted(index.line, line, side="right") - 1
    closed = (index.starts[first_piece] == index.ends[last_piece]).all(axis=1)
    heads = np.flatnonzero((p == first_piece) & closed & on_canvas)
    tails = np.flatnonzero(p == last_piece)
    if len(heads) and len(tails):
        n_lines = int(index.line.max()) + 1
        head_keys, tail_keys = pl[heads] * n_lines + line[heads], pl[tails] * n_lines + line[tails]
        at = np.minimum(np.searchsorted(head_keys, tail_keys), len(heads) - 1)
        match = head_keys[at] == tail_keys
        target = np.arange(run[-1] + 1)
        target[run[tails[match]]] = run[heads[at[match]]]
        run = target[run]
    _, first, inverse = np.unique(run, return_index=True, return_inverse=True)
    run_plane = pl[first]
    rank = np.arange(len(first)) - np.searchsorted(run_plane, run_plane, side="left") + 1
    ids = np.empty(len(p), dtype=np.int64)
    ids[order] = rank[inverse.reshape(-1)]
    return ids
