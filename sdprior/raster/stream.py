"""Rasterise large pose sets batch by batch into output arrays (memory maps): the memory of one batch,
a progress bar, and what the commands report (the first samples to draw, the share of lit pixels).

:func:`stream_sd_rasters` and :func:`stream_hd_rasters` fill caller-given (N, C, H, W) arrays (e.g.
:func:`sdprior.atomicio.open_npy` memory maps) with exactly what :func:`~sdprior.raster.rasterize` /
:func:`~sdprior.raster.rasterize_hdmap` return for all poses at once. :func:`sd_sample_bytes` and
:func:`hd_sample_bytes` are the working memory of one sample, :func:`batch_size_for` the batch that
fits a memory budget.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from .. import settings
from ..classes import N_CLASSES
from ..grid import EgoGrid, PoseNoise, RasterSpec
from .hd import rasterize_hdmap_batches
from .maps import HDMapLike, SDMapLike
from .sd import rasterize_batches

_SDSource = TypeVar("_SDSource", bound="SDMapLike | str | os.PathLike[str]")

#: memory one batch may use (bytes), and the most poses in a batch
BATCH_BYTES = 256 * 1024 * 1024
MAX_BATCH = 256
#: samples kept in memory for a picture (the PNG shows the first 8)
PREVIEW_SAMPLES = 8


def sd_sample_bytes(spec: RasterSpec) -> int:
    """Working memory (bytes) of one SD-prior sample: its raster, plus the padded skeleton and distance
    transform of the distance mode."""
    height, width = spec.grid.shape
    raster = spec.n_channels * height * width * np.dtype(spec.dtype).itemsize
    if spec.channels != "distance":
        return raster
    pad = int(math.ceil(spec.max_distance_m / spec.grid.resolution)) + 1
    return raster + (height + 2 * pad) * (width + 2 * pad) * (1 + 4 + 4)


def hd_sample_bytes(
    grid: EgoGrid,
    instances: bool = False,
    directions: bool = False,
    n_direction_classes: int = settings.N_DIRECTION_CLASSES,
) -> int:
    """Working memory (bytes) of one HD ground-truth sample: uint8 classes, int32 instance ids, uint8
    direction masks."""
    per_plane = grid.height * grid.width
    return per_plane * (N_CLASSES * (1 + (4 if instances else 0)) + ((n_direction_classes + 1) if directions else 0))


def batch_size_for(sample_bytes: int, budget_bytes: int = BATCH_BYTES) -> int:
    """Poses per batch: as many as fit ``budget_bytes`` (at least 1, at most :data:`MAX_BATCH`)."""
    return max(1, min(MAX_BATCH, budget_bytes // max(1, int(sample_bytes))))


def working_bytes(n: int, sample_bytes: int, picture: bool = False) -> int:
    """Memory (bytes) :func:`stream_sd_rasters` / :func:`stream_hd_rasters` need for ``n`` poses of
    ``sample_bytes`` each: one batch, the kept first samples and, with ``picture``, drawing them."""
    batch = min(n, batch_size_for(sample_bytes))
    return (batch + min(n, PREVIEW_SAMPLES) * (4 if picture else 1)) * int(sample_bytes)


def _bar(total: int, desc: str, progress: bool | None):  # -> tqdm
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=" samples", disable=None if progress is None else not progress)


@dataclass(frozen=True)
class SDStream:
    """What :func:`stream_sd_rasters` reports: ``preview``, the rasters of the first
    :data:`PREVIEW_SAMPLES` poses; ``lit``, the share of pixels on a road (distance mode: at distance 0)."""

    preview: np.ndarray
    lit: float


def stream_sd_rasters(
    groups: Mapping[_SDSource, np.ndarray],
    poses: np.ndarray,
    spec: RasterSpec,
    noise: PoseNoise,
    out: np.ndarray | None = None,
    progress: bool | None = False,
    batch_size: int | None = None,
) -> SDStream:
    """Rasterise ``poses`` (N, 3) with the SD map of their group: ``groups`` maps an SD map
    (:class:`~sdprior.raster.maps.SDMapLike`, or a store path) to
    the pose rows it draws (every row in one group). Rows are drawn with their row number as sample
    index (:class:`~sdprior.grid.PoseNoise` is per sample), so the rasters equal those of one
    :func:`~sdprior.raster.rasterize` call per map. ``out`` (N, C, H, W) of ``spec.dtype`` receives
    them (``None``: only the report is computed). ``progress``: a tqdm bar on stderr (``None``: when
    stderr is a terminal). ``batch_size``: default :func:`batch_size_for` the sample size.
    """
    n = len(poses)
    height, width = spec.grid.shape
    preview = np.zeros((min(n, PREVIEW_SAMPLES), spec.n_channels, height, width), dtype=spec.dtype)
    batch = batch_size or batch_size_for(sd_sample_bytes(spec))
    lit = 0
    with _bar(n, "rasterizing", progress) as bar:
        for sdmap, rows in groups.items():
            rows = np.asarray(rows, dtype=np.int64)
            batches = rasterize_batches(
                sdmap, poses[rows], spec=spec, noise=noise, sample_indices=rows, batch_size=batch
            )
            for part, block in batches:
                target = rows[part]
                if out is not None:
                    out[target] = block
                shown = target < len(preview)
                if shown.any():
                    preview[target[shown]] = block[shown]
                lit += int(np.count_nonzero(block == 0 if spec.channels == "distance" else block))
                bar.update(len(target))
    total = n * spec.n_channels * height * width
    return SDStream(preview, lit / total if total else 0.0)


@dataclass(frozen=True)
class HDStream:
    """What :func:`stream_hd_rasters` reports: ``preview``, the (semantic) ground truth of the first
    :data:`PREVIEW_SAMPLES` poses; ``class_share``, the share of pixels of each class."""

    preview: np.ndarray
    class_share: tuple[float, ...]


def stream_hd_rasters(
    hdmap: HDMapLike | str | os.PathLike[str],
    poses: np.ndarray,
    spec: RasterSpec,
    semantic: np.ndarray | None = None,
    instances: np.ndarray | None = None,
    directions: np.ndarray | None = None,
    progress: bool | None = False,
    batch_size: int | None = None,
) -> HDStream:
    """Rasterise ``hdmap``'s ground truth at ``poses`` (N, 3) into the arrays given: ``semantic``
    (N, 3, H, W) uint8, ``instances`` (N, 3, H, W) int32, ``directions`` (N, D + 1, H, W) uint8 (each
    ``None`` when not wanted), equal to :func:`~sdprior.raster.rasterize_hdmap`'s. ``progress`` and
    ``batch_size``: as in :func:`stream_sd_rasters`.
    """
    n = len(poses)
    height, width = spec.grid.shape
    want_ids, want_dirs = instances is not None, directions is not None
    preview = np.zeros((min(n, PREVIEW_SAMPLES), N_CLASSES, height, width), dtype=np.uint8)
    batch = batch_size or batch_size_for(hd_sample_bytes(spec.grid, want_ids, want_dirs, spec.n_direction_classes))
    counts = np.zeros(N_CLASSES, dtype=np.int64)
    batches = rasterize_hdmap_batches(hdmap, poses, want_ids, want_dirs, spec=spec, batch_size=batch)
    with _bar(n, "ground truth", progress) as bar:
        for part, raster in batches:
            if semantic is not None:
                semantic[part] = raster.semantic
            if instances is not None and raster.instances is not None:
                instances[part] = raster.instances
            if directions is not None and raster.directions is not None:
                directions[part] = raster.directions
            shown = slice(part.start, min(part.stop, len(preview)))
            if shown.start < shown.stop:
                preview[shown] = raster.semantic[: shown.stop - shown.start]
            counts += np.count_nonzero(raster.semantic, axis=(0, 2, 3))
            bar.update(part.stop - part.start)
    total = n * height * width
    return HDStream(preview, tuple(float(c / total) if total else 0.0 for c in counts))
