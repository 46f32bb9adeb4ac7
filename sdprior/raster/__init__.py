"""Ego-frame rasterisation of SD-map priors and HD-map ground truth.

Modules (imported lazily, so ``import sdprior.raster`` does no work):

- :mod:`~sdprior.raster.sd`: :func:`rasterize` (SD-map priors: skeleton, category, direction, distance).
- :mod:`~sdprior.raster.hd`: :func:`rasterize_hdmap` (HD ground truth: divider, ped_crossing, boundary).
- :mod:`~sdprior.raster.png`: :func:`save_raster_png` (a labelled picture of rasters).
- :mod:`~sdprior.raster.grid` (patch geometry), :mod:`~sdprior.raster.poses` (pose validation, noise,
  city -> ego), :mod:`~sdprior.raster.lineset` (pieces + spatial index, cached per map),
  :mod:`~sdprior.raster.engine` (batch drawing shared by SD and HD).

Layout (HDMapNet/P-MapNet): arrays (N, C, H, W), H = lateral range / resolution (row grows to the ego's
left), W = forward range / resolution (column grows forward), ego at the centre.
"""

from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    "rasterize": "sdprior.raster.sd",
    "CHANNEL_MODES": "sdprior.raster.sd",
    "rasterize_hdmap": "sdprior.raster.hd",
    "HDRaster": "sdprior.raster.hd",
    "HD_CLASSES": "sdprior.raster.hd",
    "save_raster_png": "sdprior.raster.png",
    "PatchGrid": "sdprior.raster.grid",
    "RasterConfigError": "sdprior.raster.grid",
    "FarPoseWarning": "sdprior.raster.poses",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
