"""Pictures of ego rasters a person can read: a labelled PNG grid of samples.

Each sample is drawn as a top-down view with the ego's forward direction (+x) to the right and its left
(+y) up (the raster's rows are flipped for display, so the picture is not mirrored), the ego vehicle as a
box at the centre with a heading arrow, a metre scale bar, and a legend of the channel colours. A second
raster set (e.g. HD ground truth) can be overlaid in other colours on the first (e.g. the SD prior).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .. import settings
from ..atomicio import atomic_path
from ..classes import CLASSES
from ..errors import ConfigError, OutputError
from ..grid import EgoGrid
from ..osm.categories import CATEGORIES
from . import colours
from .options import resolve_grid

# colours: the one key of every picture (sdprior.raster.colours), by channel name
_EGO_COLOUR = colours.EGO_BGR
_BACKGROUND = colours.BACKGROUND_BGR
_TEXT = colours.TEXT_BGR
# at most this many 0/1 channels get one colour each; more (direction classes) are coloured by orientation
_MAX_NAMED_CHANNELS = 6
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX (cv2 is imported where it draws)
_MAX_SAMPLES = 8

# ego vehicle drawn at the centre: length x width, metres (a typical car)
_EGO_SIZE_M = (4.6, 1.9)


def save_raster_png(
    path: str | Path,
    rasters: npt.ArrayLike,
    poses: npt.ArrayLike | None = None,
    range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
    resolution: float = settings.DEFAULT_RESOLUTION_M,
    channel_names: Sequence[str] | None = None,
    overlay: npt.ArrayLike | None = None,
    overlay_names: Sequence[str] | None = None,
    title: str | None = None,
    max_samples: int = _MAX_SAMPLES,
    *,
    grid: EgoGrid | None = None,
) -> Path:
    """Write a PNG of ``rasters`` (N, C, H, W) (or (C, H, W), (H, W)) to ``path`` atomically.

    The first ``max_samples`` (≤ 8) samples are drawn in a grid. 0/1 rasters get one colour per channel
    (``channel_names`` label the legend; defaults suit 1-channel skeletons, 4 SD categories and 3 HD
    classes; more than 6 channels, i.e. direction classes, are coloured by hue = line orientation; pass
    an HD direction mask without its background channel, ``directions[:, 1:]``); float
    rasters (distance mode) are drawn as a heat map, bright = near a line. ``overlay`` (same N, H, W) is
    drawn over the base rasters in its own colours. ``poses`` (N, 3) label each sample; ``range_m`` and
    ``resolution`` (or ``grid``, an :class:`~sdprior.grid.EgoGrid`) size the scale bar and the ego box.
    Returns the path written.
    """
    import cv2

    grid = resolve_grid(grid, range_m, resolution)
    base = _as_nchw(rasters, "rasters")
    if base.shape[2:] != grid.shape:
        raise ConfigError(
            f"rasters of {base.shape[2]}x{base.shape[3]} px do not match range_m={grid.range_m} at resolution "
            f"{grid.resolution:g} m ({grid.height}x{grid.width} px)"
        )
    top = _as_nchw(overlay, "overlay") if overlay is not None else None
    if top is not None and (top.shape[0] != base.shape[0] or top.shape[2:] != base.shape[2:]):
        raise ConfigError(f"overlay shape {top.shape} does not match rasters shape {base.shape}")
    n = min(len(base), max(1, int(max_samples)), _MAX_SAMPLES)
    pose_array = None if poses is None else np.asarray(poses, dtype=float).reshape(-1, 3)

    scale = max(1, int(round(720 / grid.width)))
    base_names = _default_names(base.shape[1], channel_names)
    top_names = _default_names(top.shape[1], overlay_names, overlay=True) if top is not None else None
    tiles = []
    for k in range(n):
        tile = render_sample(base[k], None if top is None else top[k], scale, base_names, top_names)
        label = f"sample {k}"
        if pose_array is not None and k < len(pose_array):
            x, y, yaw = pose_array[k]
            label += f"   pose x={x:.1f} m  y={y:.1f} m  yaw={yaw:.1f} deg"
        tiles.append(_decorate(tile, grid, scale, label))

    columns = 1 if tiles[0].shape[1] >= 800 or n == 1 else 2
    sheet = _grid(tiles, columns)
    legend = _legend(base, base_names, top, top_names, sheet.shape[1])
    header = _text_strip(
        title
        or f"ego rasters {grid.range_x:g} x {grid.range_y:g} m @ {grid.resolution:g} m/px ({n} of {len(base)} samples)",
        sheet.shape[1],
        34,
        0.7,
    )
    image = np.concatenate([header, sheet, legend], axis=0)

    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OutputError(f"cannot write {path}: OpenCV could not encode the PNG")
    return path


def _as_nchw(array: npt.ArrayLike, name: str) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[None, None]
    elif array.ndim == 3:
        array = array[None]
    if array.ndim != 4 or array.shape[0] == 0:
        raise ConfigError(f"{name} must be (N, C, H, W), (C, H, W) or (H, W); got shape {array.shape}")
    return array


def _default_names(channels: int, names: Sequence[str] | None, overlay: bool = False) -> list[str]:
    if names is not None:
        if len(names) != channels:
            raise ConfigError(f"{len(names)} channel names given for {channels} channels")
        return list(names)
    if channels == 1:
        return ["HD map" if overlay else "SD road centre line"]
    if channels == len(CLASSES):
        return list(CLASSES)
    if channels == len(CATEGORIES):
        return list(CATEGORIES)
    return [f"channel {c}" for c in range(channels)]


def _palette(names: Sequence[str]) -> list[tuple[int, int, int]]:
    """The colour key's colour of each named channel (:func:`sdprior.raster.colours.colours_for`)."""
    return colours.colours_for(names)


def _colourise(raster: np.ndarray, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) colour image and (H, W) bool lit mask of one (C, H, W) sample."""
    import cv2

    if np.issubdtype(raster.dtype, np.floating):
        values = raster[0].astype(np.float64)
        top = float(values.max()) or 1.0
        heat = np.clip(255 * (1 - values / top), 0, 255).astype(np.uint8)
        return cv2.applyColorMap(heat, cv2.COLORMAP_INFERNO), np.ones(values.shape, dtype=bool)
    lit = raster > 0
    count = lit.sum(axis=0)
    if raster.shape[0] > _MAX_NAMED_CHANNELS:
        # direction classes (both headings marked): hue = orientation, i.e. first lit class mod C/2
        half = max(1, raster.shape[0] // 2)
        hue = (np.argmax(lit, axis=0) % half) * 180 // half
        hsv = np.stack((hue, np.full_like(hue, 255), np.full_like(hue, 255)), axis=-1).astype(np.uint8)
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR), count > 0
    palette = np.array(_palette(names), dtype=np.float64)
    mixed = np.tensordot(lit.transpose(1, 2, 0).astype(np.float64), palette, axes=1)
    image = np.where(count[..., None] > 0, mixed / np.maximum(count, 1)[..., None], 0)
    return image.astype(np.uint8), count > 0


def render_sample(
    base: np.ndarray,
    top: np.ndarray | None = None,
    scale: int = 1,
    base_names: Sequence[str] | None = None,
    top_names: Sequence[str] | None = None,
) -> np.ndarray:
    """(H·scale, W·scale, 3) BGR picture of one (C, H, W) sample (and overlay), without decorations.

    Channels are coloured by name with the one colour key (:mod:`sdprior.raster.colours`); the names
    default by channel count (1: the SD centre line / the HD map as an overlay, 3: the HD classes, 4: the
    SD categories). Rows are flipped so that the ego's left (+y) is up and forward (+x) is to the right.
    """
    import cv2

    image, lit = _colourise(base, _default_names(base.shape[0], base_names))
    canvas = np.where(lit[..., None], image, np.array(_BACKGROUND, dtype=np.uint8)).astype(np.uint8)
    if top is not None:
        over, over_lit = _colourise(top, _default_names(top.shape[0], top_names, overlay=True))
        blended = (0.3 * canvas + 0.7 * over).astype(np.uint8)
        canvas = np.where(over_lit[..., None], blended, canvas)
    canvas = canvas[::-1]  # row grows to the left (+y): flip so that left is up
    return cv2.resize(np.ascontiguousarray(canvas), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def _decorate(tile: np.ndarray, grid: EgoGrid, scale: int, label: str) -> np.ndarray:
    """Ego box, heading arrow, scale bar and axis labels on a display tile; a label strip above it."""
    import cv2

    tile = tile.copy()
    px_per_m = scale / grid.resolution
    h, w = tile.shape[:2]
    column, row = grid.ego_to_pixel((0.0, 0.0)) * scale  # the ego position on the (unflipped) raster
    cx, cy = column, h - row  # display rows are flipped: left (+y) is up
    half_l, half_w = _EGO_SIZE_M[0] / 2 * px_per_m, _EGO_SIZE_M[1] / 2 * px_per_m
    box = np.array([[cx - half_l, cy - half_w], [cx + half_l, cy + half_w]])
    cv2.rectangle(tile, tuple(int(v) for v in box[0]), tuple(int(v) for v in box[1]), _EGO_COLOUR, -1)
    cv2.rectangle(tile, tuple(int(v) for v in box[0]), tuple(int(v) for v in box[1]), (255, 255, 255), 1)
    arrow = max(6 * px_per_m, 18)
    cv2.arrowedLine(tile, (int(cx), int(cy)), (int(cx + arrow), int(cy)), _EGO_COLOUR, 2, cv2.LINE_AA, tipLength=0.3)

    bar_m = _nice_length(grid.range_x / 6)
    bar_px = int(round(bar_m * px_per_m))
    x0, y0 = 12, h - 14
    cv2.line(tile, (x0, y0), (x0 + bar_px, y0), _TEXT, 2)
    for x in (x0, x0 + bar_px):
        cv2.line(tile, (x, y0 - 5), (x, y0 + 5), _TEXT, 2)
    cv2.putText(tile, f"{bar_m:g} m", (x0, y0 - 9), _FONT, 0.5, _TEXT, 1, cv2.LINE_AA)

    # axis glyph, bottom right: +x (forward) to the right, +y (left) up
    ox, oy = w - 90, h - 16
    cv2.rectangle(tile, (ox - 8, oy - 52), (w - 4, oy + 10), (20, 20, 20), -1)
    cv2.arrowedLine(tile, (ox, oy), (ox + 40, oy), _TEXT, 1, cv2.LINE_AA, tipLength=0.25)
    cv2.arrowedLine(tile, (ox, oy), (ox, oy - 40), _TEXT, 1, cv2.LINE_AA, tipLength=0.25)
    cv2.putText(tile, "+x fwd", (ox + 30, oy - 4), _FONT, 0.4, _TEXT, 1, cv2.LINE_AA)
    cv2.putText(tile, "+y left", (ox + 4, oy - 38), _FONT, 0.4, _TEXT, 1, cv2.LINE_AA)
    cv2.rectangle(tile, (0, 0), (w - 1, h - 1), (120, 120, 120), 1)
    return np.concatenate([_text_strip(label, w, 24, 0.5), tile], axis=0)


def _nice_length(target_m: float) -> float:
    """Largest 1/2/5 × 10^k metres not above ``target_m``."""
    power = 10 ** math.floor(math.log10(target_m))
    return max(m * power for m in (1, 2, 5) if m * power <= target_m)


def _text_strip(text: str, width: int, height: int, size: float) -> np.ndarray:
    import cv2

    strip = np.full((height, width, 3), 20, dtype=np.uint8)
    cv2.putText(strip, text, (8, height - 9), _FONT, size, _TEXT, 1, cv2.LINE_AA)
    return strip


def _grid(tiles: list[np.ndarray], columns: int, gap: int = 6) -> np.ndarray:
    th, tw = tiles[0].shape[:2]
    rows = math.ceil(len(tiles) / columns)
    sheet = np.full((rows * th + (rows + 1) * gap, columns * tw + (columns + 1) * gap, 3), 20, dtype=np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, columns)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        sheet[y : y + th, x : x + tw] = tile
    return sheet


def _legend(
    base: np.ndarray, base_names: list[str], top: np.ndarray | None, top_names: list[str] | None, width: int
) -> np.ndarray:
    import cv2

    entries: list[tuple[tuple[int, int, int], str]] = []
    if np.issubdtype(base.dtype, np.floating):
        entries.append(
            ((255, 255, 255), f"distance heat map: bright = on a line, dark = {float(base.max()):g} m or more")
        )
    elif base.shape[1] > _MAX_NAMED_CHANNELS:
        entries.append(
            ((255, 255, 255), f"{base.shape[1]} direction classes: hue = line orientation (heading mod 180 deg)")
        )
    else:
        entries += list(zip(_palette(base_names), base_names))
    if top is not None and top_names is not None:
        entries += [(colour, f"{name} (overlay)") for colour, name in zip(_palette(top_names), top_names)]
    entries.append((_EGO_COLOUR, "ego vehicle (box at the centre), arrow = heading"))
    rows: list[list[tuple[tuple[int, int, int], str]]] = [[]]
    x = 10
    for colour, name in entries:
        needed = 30 + 9 * len(name) + 20
        if x + needed > width and rows[-1]:
            rows.append([])
            x = 10
        rows[-1].append((colour, name))
        x += needed
    strip = np.full((28 * len(rows) + 8, width, 3), 20, dtype=np.uint8)
    for r, row in enumerate(rows):
        x, y = 10, 8 + 28 * r
        for colour, name in row:
            cv2.rectangle(strip, (x, y + 4), (x + 20, y + 18), colour, -1)
            cv2.putText(strip, name, (x + 28, y + 16), _FONT, 0.5, _TEXT, 1, cv2.LINE_AA)
            x += 30 + 9 * len(name) + 20
    return strip
