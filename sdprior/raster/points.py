"""Bird's-eye pictures of LiDAR points in the ego patch, with the HD ground truth and SD prior over them.

Points (N, >=3) in the ego frame (x forward, y left, z up, metres) are binned into the patch's pixels
(:class:`~sdprior.grid.EgoGrid`: column = (x + X/2)/r, row = (y + Y/2)/r) and each pixel is coloured by
the highest point's height or the mean intensity (colour map :data:`~sdprior.raster.colours.POINTS_COLORMAP`);
HD classes and SD lines are drawn over them in the colours of :mod:`sdprior.raster.colours`. The picture
has the layout of every sdprior picture (:mod:`sdprior.raster.png`): forward to the right, left up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..grid import EgoGrid
from . import colours
from .sensor_png import draw_legend_entries, map_legend_entries, overlay_maps, picture_scale, save_sensor_png

#: colour scales: height in metres (ego frame; the ground is near z = 0), intensity 0..255
HEIGHT_RANGE_M = (-1.0, 3.0)
COLOUR_MODES = ("height", "intensity")


def points_in_patch(points: np.ndarray, grid: EgoGrid) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) int64 of the points inside the patch, and the boolean mask of those points."""
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    col_row = grid.ego_to_pixel(xy)
    cols, rows = np.floor(col_row[:, 0]).astype(np.int64), np.floor(col_row[:, 1]).astype(np.int64)
    inside = (cols >= 0) & (cols < grid.width) & (rows >= 0) & (rows < grid.height)
    return np.stack([rows[inside], cols[inside]]), inside


def points_image(points: np.ndarray, grid: EgoGrid, colour_by: str = "height") -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 BGR image and (H, W) bool mask of the pixels holding a point (raster rows: row
    grows with y, not yet flipped for display)."""
    import cv2

    if colour_by not in COLOUR_MODES:
        raise ConfigError(f"colour_by must be one of {', '.join(COLOUR_MODES)}, not {colour_by!r}")
    (rows, cols), inside = points_in_patch(points, grid)
    flat = rows * grid.width + cols
    n_pixels = grid.height * grid.width
    lit = np.bincount(flat, minlength=n_pixels) > 0
    if colour_by == "height":
        value = np.full(n_pixels, -np.inf)
        np.maximum.at(value, flat, points[inside, 2].astype(np.float64))
        lo, hi = HEIGHT_RANGE_M
    else:
        total = np.bincount(flat, weights=points[inside, 3].astype(np.float64), minlength=n_pixels)
        value = total / np.maximum(np.bincount(flat, minlength=n_pixels), 1)
        lo, hi = 0.0, max(float(np.percentile(points[inside, 3], 99)) if inside.any() else 1.0, 1.0)
    scaled = np.clip((np.where(lit, value, lo) - lo) / (hi - lo), 0.0, 1.0)
    image = cv2.applyColorMap((255 * scaled).astype(np.uint8).reshape(grid.shape), colours.POINTS_COLORMAP)
    return image, lit.reshape(grid.shape)


def render_points(
    points: np.ndarray,
    grid: EgoGrid,
    hd: np.ndarray | None = None,
    sd: np.ndarray | None = None,
    colour_by: str = "height",
    scale: int = 1,
) -> np.ndarray:
    """(H·scale, W·scale, 3) BGR picture, display orientation (left up): points, then the SD prior's lit
    pixels ((C, H, W), any channel; :data:`~sdprior.raster.colours.SD_BGR`), then the HD classes
    ((3, H, W) 0/1, :data:`~sdprior.raster.colours.HD_CLASS_BGR`) on top."""
    image, lit = points_image(points, grid, colour_by)
    return overlay_maps(image, lit, grid, hd, sd, scale)


def save_points_png(
    path: str | Path,
    points: np.ndarray,
    grid: EgoGrid,
    hd: np.ndarray | None = None,
    sd: np.ndarray | None = None,
    colour_by: str = "height",
    title: str = "",
    label: str = "",
) -> Path:
    """Write the picture of :func:`render_points` with the ego box, scale bar, a title and a legend,
    atomically. Returns the path written."""
    scale = picture_scale(grid)
    tile = render_points(points, grid, hd, sd, colour_by, scale)
    return save_sensor_png(
        path, tile, grid, scale, title, label, lambda width: _legend(width, colour_by, hd is not None, sd is not None)
    )


def _legend(width: int, colour_by: str, with_hd: bool, with_sd: bool) -> np.ndarray:
    import cv2

    strip = np.full((64, width, 3), 20, dtype=np.uint8)
    # the colour bar of the points
    bar = cv2.applyColorMap(np.linspace(0, 255, 160).astype(np.uint8)[None, :].repeat(14, 0), colours.POINTS_COLORMAP)
    strip[10:24, 10:170] = bar
    scale_text = (
        f"points: highest z {HEIGHT_RANGE_M[0]:g} .. {HEIGHT_RANGE_M[1]:g} m"
        if colour_by == "height"
        else "points: mean intensity, low .. high"
    )
    cv2.putText(strip, scale_text, (178, 22), 0, 0.5, colours.TEXT_BGR, 1, cv2.LINE_AA)
    draw_legend_entries(strip, map_legend_entries(with_hd, with_sd), top=36)
    return strip
