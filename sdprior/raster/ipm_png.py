"""Bird's-eye pictures of a camera ground-plane projection (IPM), with the HD ground truth and SD prior over it.

The IPM image ((3, H, W) uint8 RGB in the HDMapNet patch layout, :func:`sdprior.sensors.ground_projection.ipm`) is
shown as it is where a camera sees the ground and in :data:`~sdprior.raster.colours.BACKGROUND_BGR`
elsewhere; the SD prior is blended over it and the HD classes drawn on top, in the colours of
:mod:`sdprior.raster.colours`. Layout of every sdprior picture (:mod:`sdprior.raster.png`): forward to
the right, left up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..grid import EgoGrid
from . import colours
from .sensor_png import draw_legend_entries, map_legend_entries, overlay_maps, picture_scale, save_sensor_png


def render_ipm(
    bev: np.ndarray,
    grid: EgoGrid,
    seen: np.ndarray | None = None,
    hd: np.ndarray | None = None,
    sd: np.ndarray | None = None,
    scale: int = 1,
) -> np.ndarray:
    """(H·scale, W·scale, 3) BGR picture, display orientation (left up): the IPM (``seen``: (H, W) bool of
    the cells a camera sees, default where the image is not all 0), the SD prior's lit pixels blended
    over it, the HD classes ((3, H, W) 0/1) on top."""
    image = np.asarray(bev).transpose(1, 2, 0)[..., ::-1]  # RGB planes -> BGR pixels
    lit = np.asarray(seen) if seen is not None else image.any(axis=-1)
    return overlay_maps(image, lit, grid, hd, sd, scale)


def save_ipm_png(
    path: str | Path,
    bev: np.ndarray,
    grid: EgoGrid,
    seen: np.ndarray | None = None,
    hd: np.ndarray | None = None,
    sd: np.ndarray | None = None,
    title: str = "",
    label: str = "",
) -> Path:
    """Write :func:`render_ipm` with the ego box, scale bar, a title and a legend, atomically."""
    scale = picture_scale(grid)
    tile = render_ipm(bev, grid, seen, hd, sd, scale)
    return save_sensor_png(path, tile, grid, scale, title, label, lambda w: _legend(w, hd is not None, sd is not None))


def _legend(width: int, with_hd: bool, with_sd: bool) -> np.ndarray:
    strip = np.full((34, width, 3), 20, dtype=np.uint8)
    entries = [(colours.BACKGROUND_BGR, "no camera sees"), *map_legend_entries(with_hd, with_sd)]
    draw_legend_entries(strip, entries, top=10, outline=True)
    return strip
