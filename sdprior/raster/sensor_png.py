"""What the bird's-eye pictures of one sample's sensor data share (:mod:`sdprior.raster.points` for LiDAR,
:mod:`sdprior.raster.ipm_png` for the camera projection): the SD prior blended over the sensor image and
the HD classes drawn on top, flipped to display orientation (forward to the right, left up) and scaled;
the ego box, scale bar, title and legend around it; the legend's map entries; the atomic PNG write.
Colours: :mod:`sdprior.raster.colours`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..atomicio import atomic_path
from ..classes import CLASSES
from ..errors import OutputError
from ..grid import EgoGrid
from . import colours
from .png import _decorate, _text_strip


def overlay_maps(
    image: np.ndarray,
    lit: np.ndarray,
    grid: EgoGrid,
    hd: np.ndarray | None = None,
    sd: np.ndarray | None = None,
    scale: int = 1,
) -> np.ndarray:
    """(H·scale, W·scale, 3) BGR picture, display orientation (left up), of ``image`` ((H, W, 3) BGR in
    raster rows: row grows with y) where ``lit`` ((H, W) bool) and the background elsewhere, the SD
    prior's lit pixels ((C, H, W), any channel) blended over it, the HD classes ((3, H, W) 0/1) on top."""
    import cv2

    canvas = np.where(lit[..., None], image, np.array(colours.BACKGROUND_BGR, dtype=np.uint8)).astype(np.uint8)
    if sd is not None:
        sd_lit = np.asarray(np.asarray(sd).reshape(-1, *grid.shape).astype(bool).any(axis=0))
        blend = (0.35 * canvas + 0.65 * np.array(colours.SD_BGR)).astype(np.uint8)
        canvas = np.where(sd_lit[..., None], blend, canvas)
    if hd is not None:
        for name, plane in zip(CLASSES, np.asarray(hd).reshape(-1, *grid.shape)):
            canvas[plane.astype(bool)] = colours.HD_CLASS_BGR[name]
    canvas = np.ascontiguousarray(canvas[::-1])  # row grows to the left (+y): flip so that left is up
    return cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def picture_scale(grid: EgoGrid) -> int:
    """Whole-number upscaling that makes the patch about 720 pixels wide (at least 1)."""
    return max(1, int(round(720 / grid.width)))


def save_sensor_png(
    path: str | Path,
    tile: np.ndarray,
    grid: EgoGrid,
    scale: int,
    title: str,
    label: str,
    legend: Callable[[int], np.ndarray],
) -> Path:
    """Write ``tile`` (:func:`overlay_maps` at ``scale``) with the ego box, scale bar and ``label``, the
    ``title`` above and ``legend(width)`` below, atomically; returns the path written."""
    import cv2

    decorated = _decorate(tile, grid, scale, label)
    width = decorated.shape[1]
    image = np.concatenate([_text_strip(title, width, 34, 0.6), decorated, legend(width)], axis=0)
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OutputError(f"cannot write {path}: OpenCV could not encode the PNG")
    return path


def map_legend_entries(with_hd: bool, with_sd: bool) -> list[tuple[colours.BGR, str]]:
    """The legend's (colour, name) entries of the maps drawn over a sensor picture, and the ego box."""
    entries: list[tuple[colours.BGR, str]] = []
    if with_hd:
        entries += [(colours.HD_CLASS_BGR[name], f"HD {name}") for name in CLASSES]
    if with_sd:
        entries.append((colours.SD_BGR, "SD prior"))
    entries.append((colours.EGO_BGR, "ego"))
    return entries


def draw_legend_entries(
    strip: np.ndarray, entries: list[tuple[colours.BGR, str]], top: int, outline: bool = False
) -> None:
    """Draw a row of colour swatches (14 px high from row ``top``, grey-outlined with ``outline``) and
    their names into ``strip``, left to right."""
    import cv2

    x = 10
    for colour, name in entries:
        cv2.rectangle(strip, (x, top), (x + 20, top + 14), colour, -1)
        if outline:
            cv2.rectangle(strip, (x, top), (x + 20, top + 14), (90, 90, 90), 1)
        cv2.putText(strip, name, (x + 26, top + 12), 0, 0.5, colours.TEXT_BGR, 1, cv2.LINE_AA)
        x += 40 + 9 * len(name)
