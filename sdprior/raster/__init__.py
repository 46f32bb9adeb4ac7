"""Ego-frame rasterisation of SD-map priors and HD-map ground truth.

- :mod:`~sdprior.raster.sd`: :func:`rasterize` (SD-map priors: skeleton, category, direction, distance),
  :func:`rasterize_batches` (the same, a batch of poses at a time).
- :mod:`~sdprior.raster.hd`: :func:`rasterize_hdmap` -> :class:`HDRaster` (HD ground truth: divider,
  ped_crossing, boundary; optional instance ids and direction masks), :func:`rasterize_hdmap_batches`.
- :mod:`~sdprior.raster.stream`: large pose sets batch by batch into output arrays (memory maps), with a
  progress bar (what ``sdprior rasterize`` and ``sdprior gt`` run).
- :mod:`~sdprior.raster.png`: :func:`save_raster_png` (a labelled picture of rasters).
- :mod:`~sdprior.raster.maps` (what the rasterisers read from a map: :class:`SDMapLike`,
  :class:`HDMapLike`; the per-map segment-index cache), :mod:`~sdprior.raster.poses` (city -> ego,
  far-pose warnings), :mod:`~sdprior.raster.engine` (batch drawing shared by SD and HD),
  :mod:`~sdprior.raster.options` (plain keywords vs. spec / grid / noise objects).

Layout (HDMapNet/P-MapNet) is that of :class:`sdprior.grid.EgoGrid`: arrays (N, C, H, W),
H = lateral range / resolution (row grows to the ego's left), W = forward range / resolution (column
grows forward), ego at the centre. Importing this package loads numpy and shapely only (OpenCV and
geopandas are imported by the functions that use them).
"""

from __future__ import annotations

from ..settings import CHANNEL_MODES
from .hd import HDRaster, rasterize_hdmap, rasterize_hdmap_batches
from .maps import HDMapLike, SDMapLike
from .png import save_raster_png
from .poses import FarPoseWarning
from .sd import rasterize, rasterize_batches

__all__ = [
    "CHANNEL_MODES",
    "FarPoseWarning",
    "HDMapLike",
    "HDRaster",
    "SDMapLike",
    "rasterize",
    "rasterize_batches",
    "rasterize_hdmap",
    "rasterize_hdmap_batches",
    "save_raster_png",
]
