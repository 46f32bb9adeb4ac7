"""Batch drawing engine shared by the SD-prior and HD ground-truth rasterisers.

For a batch of N poses: one segment-index query (all patch boxes at once), one vectorised city -> ego
-> pixel transform of every selected (patch, piece) pair (ego -> pixel by
:meth:`sdprior.grid.EgoGrid.ego_to_pixel`, the one pixel rule), then one ``cv2.polylines`` call per
output plane (and colour), each drawing all of that plane's pieces. No Python loop runs over pieces or
samples.

Drawing is sub-pixel accurate: coordinates go to OpenCV in fixed point (``shift`` = :data:`SHIFT`
fraction bits). OpenCV puts pixel centres at integer coordinates, so the continuous pixel coordinate
u (pixel j spans [j, j+1)) is passed as u - 0.5. Lines are drawn with ``cv2.LINE_8`` (values stay
exactly 0 or the colour) and OpenCV's round joints; ``thickness`` is OpenCV's, in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import SegmentIndex
from ..grid import EgoGrid
from .poses import city_to_ego

#: fixed-point fraction bits given to OpenCV's drawing functions (``shift``): 1/256 pixel
SHIFT = 8

# fixed-point coordinates are clipped to this magnitude so that OpenCV's int32 input never overflows
_FIXED_LIMIT = float(1 << 30)


@dataclass(frozen=True)
class Selection:
    """Pieces selected for a batch: ``sample`` (P,) row of the pose, ``piece`` (P,) index into the segment
    index, ``pixels`` (P, 2, 2) int32 fixed-point (x=column, y=row) end points on the (padded) canvas."""

    sample: np.ndarray
    piece: np.ndarray
    pixels: np.ndarray


def patch_boxes(poses: np.ndarray, grid: EgoGrid, pad_m: float = 0.0) -> np.ndarray:
    """(N, 4) city-frame axis-aligned boxes (xmin, ymin, xmax, ymax) around each rotated patch + ``pad_m``."""
    yaw = np.radians(poses[:, 2])
    cos, sin = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    half_x = cos * grid.range_x / 2 + sin * grid.range_y / 2 + pad_m
    half_y = sin * grid.range_x / 2 + cos * grid.range_y / 2 + pad_m
    return np.stack((poses[:, 0] - half_x, poses[:, 1] - half_y, poses[:, 0] + half_x, poses[:, 1] + half_y), axis=1)


def select(index: SegmentIndex, poses: np.ndarray, grid: EgoGrid, thickness: int, pad_px: int = 0) -> Selection:
    """Query the pieces near each patch and project them to fixed-point pixels of a canvas of
    (H + 2·pad_px, W + 2·pad_px) pixels centred on the ego."""
    margin_m = (thickness + 1 + pad_px) * grid.resolution  # pieces just outside still paint edge pixels
    sample, piece = index.query(patch_boxes(poses, grid, margin_m))
    if len(sample) == 0:
        return Selection(sample, piece, np.zeros((0, 2, 2), dtype=np.int32))
    ends = np.stack((index.starts[piece], index.ends[piece]))  # (2, P, 2): end point, pair, xy
    fixed = grid.ego_to_pixel(city_to_ego(ends, poses[sample]))  # continuous (column, row)
    fixed += pad_px - 0.5  # the padded canvas; OpenCV's pixel centres are at integers
    fixed *= 1 << SHIFT
    np.rint(fixed, out=fixed)
    np.clip(fixed, -_FIXED_LIMIT, _FIXED_LIMIT, out=fixed)
    # keep the pieces that reach the canvas (grown by the line's half-width): OpenCV need not clip the rest
    reach = (thickness / 2 + 2) * (1 << SHIFT)
    low, high = np.minimum(fixed[0], fixed[1]), np.maximum(fixed[0], fixed[1])
    limit = np.array([grid.width + 2 * pad_px - 1, grid.height + 2 * pad_px - 1]) * (1 << SHIFT) + reach
    keep = ((high >= -reach) & (low <= limit)).all(axis=1)
    pixels = np.ascontiguousarray(fixed[:, keep].astype(np.int32).transpose(1, 0, 2))
    return Selection(sample[keep], piece[keep], pixels)


def draw(
    canvas: np.ndarray, plane: np.ndarray, pixels: np.ndarray, thickness: int, values: np.ndarray | None = None
) -> None:
    """Draw pieces ``pixels`` (P, 2, 2) fixed point onto ``canvas[plane[p]]`` of a (G, H, W) canvas.

    Each piece gets colour ``values[p]`` (default 1). Pieces are grouped by (plane, colour) so that one
    ``cv2.polylines`` call draws a whole group; groups of higher colour are drawn later (win overlaps).
    """
    import cv2

    if len(plane) == 0:
        return
    if values is None:
        keys = plane.astype(np.int64)
        n_values = 1
    else:
        n_values = int(values.max()) + 1
        keys = plane.astype(np.int64) * n_values + values
    order = np.argsort(keys, kind="stable")
    keys, pixels = keys[order], pixels[order]
    cuts = np.flatnonzero(keys[1:] != keys[:-1]) + 1
    starts = np.concatenate(([0], cuts)).tolist()
    stops = np.concatenate((cuts, [len(keys)])).tolist()
    for start, stop in zip(starts, stops):
        target, colour = divmod(int(keys[start]), n_values)
        cv2.polylines(  # type: ignore[call-overload]  # (P, 2, 2) int32: P two-point polylines, one call
            canvas[target], pixels[start:stop], False, colour if values is not None else 1, thickness, cv2.LINE_8, SHIFT
        )


def direction_class(heading_deg: np.ndarray, n_classes: int) -> np.ndarray:
    """Class of each heading (degrees): class k is centred on k·360/n degrees, i.e. round(θ·n/360) mod n."""
    step = 360.0 / n_classes
    return (np.floor(np.mod(heading_deg, 360.0) / step + 0.5).astype(np.int64)) % n_classes


def ego_headings(index: SegmentIndex, selection: Selection, poses: np.ndarray) -> np.ndarray:
    """Ego-frame heading (degrees CCW from forward) of each selected piece: city heading minus yaw."""
    return index.heading_deg[selection.piece] - poses[selection.sample, 2]


def both_direction_planes(
    index: SegmentIndex, selection: Selection, poses: np.ndarray, n_classes: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample, class, pixels) for each selected piece drawn twice: heading class and heading + 180°."""
    heading = ego_headings(index, selection, poses)
    classes = np.concatenate((direction_class(heading, n_classes), direction_class(heading + 180.0, n_classes)))
    sample = np.concatenate((selection.sample, selection.sample))
    pixels = np.concatenate((selection.pixels, selection.pixels))
    return sample, classes, pixels
