"""Bird's-eye pictures of a camera ground-plane projection (IPM), with the HD ground truth and SD prior over it.

The IPM image ((3, H, W) uint8 RGB in the HDMapNet patch layout, :func:`sdprior.sensors.cameras.ipm`) is
shown as it is where a camera sees the ground and in :data:`~sdprior.raster.colours.BACKGROUND_BGR`
elsewhere; the SD prior is blended over it and the HD classes drawn on top, in the colours of
:mod:`sdprior.raster.colours`. Layout of every sdprior picture (:mod:`sdprior.raster.png`): forward to
the right, left up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomicio import atomic_path
from ..classes import CLASSES
from ..errors import OutputError
from ..grid import EgoGrid
from . import colours
from .png import _decorate, _text_strip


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
    import cv2

    image = np.asarray(bev).transpose(1, 2, 0)[..., ::-1]  # RGB planes -> BGR pixels
    lit = np.asarray(seen) if seen is not None else image.any(axis=-1)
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
    import cv2

    scale = max(1, int(round(720 / grid.width)))
    tile = _decorate(render_ipm(bev, grid, seen, hd, sd, scale), grid, scale, label)
    width = tile.shape[1]
    image = np.concatenate([_text_strip(title, width, 34, 0.6), tile, _legend(width, hd is not None, sd is not None)])
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OutputError(f"cannot write {path}: OpenCV could not encode the PNG")
    return path


def _legend(width: int, with_hd: bool, with_sd: bool) -> np.ndarray:
    import cv2

    strip = np.full((34, width, 3), 20, dtype=np.uint8)
    entries: list[tuple[colours.BGR, str]] = [(colours.BACKGROUND_BGR, "no camera sees")]
    if with_hd:
        entries += [(colours.HD_CLASS_BGR[name], f"HD {name}") for name in CLASSES]
    if with_sd:
        entries.append((colours.SD_BGR, "SD prior"))
    entries.append((colours.EGO_BGR, "ego"))
    x = 10
    for colour, name in entries:
        cv2.rectangle(strip, (x, 10), (x + 20, 24), colour, -1)
        cv2.rectangle(strip, (x, 10), (x + 20, 24), (90, 90, 90), 1)
        cv2.putText(strip, name, (x + 26, 22), 0, 0.5, colours.TEXT_BGR, 1, cv2.LINE_AA)
        x += 40 + 9 * len(name)
    return strip
