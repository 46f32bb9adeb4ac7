"""SD-map priors: rasterise an SD map's road centre lines into ego patches (P-MapNet's SD input)."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .. import settings
from ..errors import ConfigError
from ..geometry import SegmentIndex
from ..grid import EgoGrid, PoseNoise, RasterSpec, positive_int
from ..osm.categories import CATEGORIES
from ..poses.check import as_poses, as_sample_indices
from . import engine
from .maps import SDMapLike, cached_index
from .options import resolve_noise, resolve_spec
from .poses import far_pose_mask, warn_far


def sd_index(sdmap: SDMapLike) -> SegmentIndex:
    """The segment index of an SD map (label = category index in ``CATEGORIES``), built once per map object.

    ``sdmap`` is an :class:`sdprior.store.SDMap` or any :class:`~sdprior.raster.maps.SDMapLike`.
    """
    lines = sdmap.lines
    token = (len(lines), getattr(sdmap, "sha256", None))  # maps are values: a cheap check suffices

    def build() -> SegmentIndex:
        categories = getattr(sdmap, "line_category", None)
        if categories is None:
            labels = np.zeros(len(lines), dtype=np.int64)
        else:
            number = {name: i for i, name in enumerate(CATEGORIES)}
            labels = np.array([number.get(c, number["special"]) for c in categories], dtype=np.int64)
        return SegmentIndex.build(lines, labels)

    return cached_index(sdmap, token, build)


def rasterize(
    sdmap: SDMapLike | str | os.PathLike[str],
    poses: npt.ArrayLike,
    range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
    resolution: float = settings.DEFAULT_RESOLUTION_M,
    thickness_px: int = settings.DEFAULT_THICKNESS_PX,
    thickness_m: float | None = None,
    channels: str = settings.DEFAULT_CHANNELS,
    noise_xy_m: float = 0.0,
    noise_yaw_deg: float = 0.0,
    seed: int = 0,
    sample_indices: npt.ArrayLike | None = None,
    n_direction_classes: int = settings.N_DIRECTION_CLASSES,
    max_distance_m: float = settings.DEFAULT_MAX_DISTANCE_M,
    *,
    spec: RasterSpec | None = None,
    noise: PoseNoise | None = None,
) -> np.ndarray:
    """Rasterise ``sdmap``'s centre lines into one ego patch per pose.

    ``sdmap``: an :class:`~sdprior.store.SDMap` (any :class:`~sdprior.raster.maps.SDMapLike`), or the
    path of a store written by ``sdprior extract`` (opened on each call: open it once with
    :func:`sdprior.load_sdmap` for repeated calls, so that its index is built once).
    ``poses``: (N, 3) city-frame x, y (metres) and yaw (degrees CCW from east), or one (3,) pose.

    The raster is described by ``spec`` (a :class:`~sdprior.grid.RasterSpec`) or, equivalently, by the
    plain keywords ``range_m=(X, Y)`` (patch length forward and width sideways, metres),
    ``resolution`` (metres/pixel), ``thickness_px`` / ``thickness_m``, ``channels``,
    ``n_direction_classes`` and ``max_distance_m`` (defaults: :mod:`sdprior.settings`). Likewise the
    noise is ``noise`` (a :class:`~sdprior.grid.PoseNoise`) or ``noise_xy_m`` / ``noise_yaw_deg`` /
    ``seed``. A plain keyword that contradicts the object given raises
    :class:`~sdprior.errors.ConfigError`.

    Returns (N, C, H, W) on the :class:`~sdprior.grid.EgoGrid` layout: H = Y/resolution rows (row grows
    to the ego's left, +y), W = X/resolution columns (column grows forward, +x), ego at the centre.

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

    Misalignment augmentation (simulates GPS error and OSM misregistration): when the noise is non-zero
    each pose is perturbed before drawing by an ego-frame offset drawn from an isotropic 2-D Gaussian of
    standard deviation ``xy_m`` metres and a yaw offset of standard deviation ``yaw_deg`` degrees. Row
    r's noise comes from ``np.random.default_rng([seed, sample_indices[r]])``, so a sample's noise
    depends only on (seed, its global index), not on the batch; ``sample_indices`` defaults to
    ``arange(N)``.

    The map's segment index is built on first use and cached with the map object. Poses outside
    ``sdmap.clip_bounds`` (when the store records it), else outside the lines' bounds grown by the patch
    half-diagonal, trigger one :class:`~sdprior.raster.poses.FarPoseWarning` per call; their rasters are
    empty (distance mode: ``max_distance_m`` everywhere). Invalid poses raise
    :class:`~sdprior.errors.PoseError`, invalid settings :class:`~sdprior.errors.ConfigError`.
    """
    spec = resolve_spec(
        spec, range_m, resolution, thickness_px, thickness_m, channels, n_direction_classes, max_distance_m
    )
    job = _SDJob.prepare(sdmap, poses, spec, resolve_noise(noise, noise_xy_m, noise_yaw_deg, seed), sample_indices)
    if job.far_box is not None and job.far.any():
        warn_far(job.far, job.far_what, job.far_box)
    return job.draw(0, len(job.poses))


def rasterize_batches(
    sdmap: SDMapLike | str | os.PathLike[str],
    poses: npt.ArrayLike,
    *,
    spec: RasterSpec | None = None,
    noise: PoseNoise | None = None,
    sample_indices: npt.ArrayLike | None = None,
    batch_size: int = 256,
) -> Iterator[tuple[slice, np.ndarray]]:
    """:func:`rasterize` of ``poses`` a batch of ``batch_size`` poses at a time: yields ``(rows, rasters)``
    with ``rasters`` equal to ``rasterize(sdmap, poses, spec=spec, noise=noise)[rows]`` (``rows`` a slice
    of the pose rows), so that a large pose set needs the memory of one batch only.

    Everything is checked (and the map opened, the far-pose warning given once for all poses) when
    the function is called, before the first batch; ``spec`` / ``noise`` default to the defaults of
    :func:`rasterize`.
    """
    batch_size = positive_int("batch_size", batch_size)
    spec = resolve_spec(
        spec,
        settings.DEFAULT_RANGE_M,
        settings.DEFAULT_RESOLUTION_M,
        settings.DEFAULT_THICKNESS_PX,
        None,
        settings.DEFAULT_CHANNELS,
        settings.N_DIRECTION_CLASSES,
        settings.DEFAULT_MAX_DISTANCE_M,
    )
    job = _SDJob.prepare(sdmap, poses, spec, resolve_noise(noise, 0.0, 0.0, 0), sample_indices)
    if job.far_box is not None and job.far.any():
        warn_far(job.far, job.far_what, job.far_box)

    def batches() -> Iterator[tuple[slice, np.ndarray]]:
        for start in range(0, len(job.poses), batch_size):
            stop = min(start + batch_size, len(job.poses))
            yield slice(start, stop), job.draw(start, stop)

    return batches()


@dataclass(frozen=True)
class _SDJob:
    """What :func:`rasterize` draws: checked settings and poses, the map's index, the far poses."""

    spec: RasterSpec
    noise: PoseNoise
    poses: np.ndarray
    indices: np.ndarray
    index: SegmentIndex
    far: np.ndarray
    far_box: tuple[float, float, float, float] | None
    far_what: str

    @classmethod
    def prepare(
        cls,
        sdmap: SDMapLike | str | os.PathLike[str],
        poses: npt.ArrayLike,
        spec: RasterSpec,
        noise: PoseNoise,
        sample_indices: npt.ArrayLike | None,
    ) -> _SDJob:
        pose_array = as_poses(poses)
        indices = as_sample_indices(sample_indices, len(pose_array))
        if isinstance(sdmap, (str, os.PathLike)):
            from ..store import load_sdmap

            sdmap = load_sdmap(sdmap)
        elif not hasattr(sdmap, "lines"):
            raise ConfigError(
                f"sdmap must be an SDMap (anything with .lines) or a store path; got {type(sdmap).__name__}"
            )
        index = sd_index(sdmap)
        far_box = getattr(sdmap, "clip_bounds", None)
        what = "the SD map's clip box"
        if far_box is None and index.bounds is not None:
            grow = spec.grid.half_diagonal + (spec.max_distance_m if spec.channels == "distance" else 0.0)
            xmin, ymin, xmax, ymax = index.bounds
            far_box, what = (xmin - grow, ymin - grow, xmax + grow, ymax + grow), "the SD map's lines"
        far = far_pose_mask(pose_array, far_box)
        return cls(spec, noise, pose_array, indices, index, far, far_box, what)

    def draw(self, start: int, stop: int) -> np.ndarray:
        """The rasters of pose rows ``start:stop``."""
        spec, index, grid = self.spec, self.index, self.spec.grid
        far = self.far[start:stop]
        drawn = self.noise.apply(self.poses[start:stop], self.indices[start:stop])
        near = np.flatnonzero(~far)
        if len(near) < len(drawn):
            drawn = drawn[near]
        height, width = grid.shape
        n = stop - start
        if spec.channels == "distance":
            return _distance(index, drawn, near, n, grid, spec.max_distance_m)
        n_planes = spec.n_channels
        out = np.zeros((n, n_planes, height, width), dtype=np.uint8)
        selection = engine.select(index, drawn, grid, spec.thickness_px)
        rows = near[selection.sample]
        if spec.channels == "skeleton":
            plane, pixels = rows, selection.pixels
        elif spec.channels == "category":
            plane, pixels = rows * n_planes + index.label[selection.piece], selection.pixels
        else:
            sample, classes, pixels = engine.both_direction_planes(index, selection, drawn, n_planes)
            plane = near[sample] * n_planes + classes
        engine.draw(out.reshape(n * n_planes, height, width), plane, pixels, spec.thickness_px)
        return out


def _distance(
    index: SegmentIndex, drawn: np.ndarray, near: np.ndarray, n: int, grid: EgoGrid, max_distance_m: float
) -> np.ndarray:
    """(n, 1, H, W) float32 truncated distance (metres) to the nearest line; rows ``near`` are drawn."""
    import cv2

    height, width = grid.shape
    pad = int(math.ceil(max_distance_m / grid.resolution)) + 1
    out = np.full((n, 1, height, width), max_distance_m, dtype=np.float32)
    skeleton = np.zeros((len(drawn), height + 2 * pad, width + 2 * pad), dtype=np.uint8)
    selection = engine.select(index, drawn, grid, 1, pad_px=pad)
    engine.draw(skeleton, selection.sample, selection.pixels, 1)
    for k in np.unique(selection.sample).tolist():
        # distanceTransform measures the distance to the nearest zero pixel: the skeleton must be 0
        distance = cv2.distanceTransform(1 - skeleton[k], cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        crop = distance[pad : pad + height, pad : pad + width] * grid.resolution
        out[near[k], 0] = np.minimum(crop, max_distance_m)
    return out
