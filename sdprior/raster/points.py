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

from ..atomicio import atomic_path
from ..classes import CLASSES
from ..errors import ConfigError, OutputError
from ..grid import EgoGrid
from . import colours
from .png import _decorate, _text_strip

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
    import cv2

    image, lit = points_image(points, grid, colour_by)
    canvas = np.where(lit[..., None], image, np.array(colours.BACKGROUND_BGR, dtype=np.uint8)).astype(np.uint8)
    if sd is not None:
        sd_lit = np.asarray(np.asarray(sd).reshape(-1, *grid.shape).astype(bool).any(axis=0))
        blend = (0.35 * canvas + 0.65 * np.array(colours.SD_BGR)).astype(np.uint8)
        canvas = np.where(sd_lit[..., None], blend, canvas)
    if hd is not None:
        planes = np.asarray(hd).reshape(-1, *grid.shape)
        for name, plane in zip(CLASSES, planes):
            canvas[plane.astype(bool)] = colours.HD_CLASS_BGR[name]
    canvas = np.ascontiguousarray(canvas[::-1])  # row grows to the left (+y): flip so that left is up
    return cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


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
    import cv2

    scale = max(1, int(round(720 / grid.width)))
    tile = _decorate(render_points(points, grid, hd, sd, colour_by, scale), grid, scale, label)
    width = tile.shape[1]
    header = _text_strip(title, width, 34, 0.6)
    legend = _legend(width, colour_by, hd is not None, sd is not None)
    image = np.concatenate([header, tile, legend], axis=0)
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OutputError(f"cannot write {path}: OpenCV could not encode the PNG")
    return path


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
    entries: list[tuple[tuple[int, int, int], str]] = []
    if with_hd:
        entries += [(colours.HD_CLASS_BGR[name], f"HD {name}") for name in CLASSES]
    if with_sd:
        entries.append((colours.SD_BGR, "SD prior"))
    entries.append((colours.EGO_BGR, "ego"))
    x = 10
    for colour, name in entries:
        cv2.rectangle(strip, (x, 36), (x + 20, 50), colour, -1)
        cv2.putText(strip, name, (x + 26, 48), 0, 0.5, colours.TEXT_BGR, 1, cv2.LINE_AA)
        x += 40 + 9 * len(name)
    return strip
