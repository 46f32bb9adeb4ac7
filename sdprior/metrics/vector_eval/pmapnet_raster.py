"""Step 3-5 of P-MapNet's protocol: the parts of a chunk of frames drawn into per-class instance masks, read
back as one flat table of instances (their pixel sets, boxes and confidences).

Each (frame, class) mask (``pmapnet``), or each part (``pmapnet-fixed``), is drawn on a band of the canvas
rows its lines can touch (their pixel rows padded by more than the line's half thickness, cut to the
canvas), full width, and the bands of a chunk are stacked in one array: OpenCV's rasterisation is
translation-invariant and clips at the canvas border exactly as on the whole canvas (tested against
whole-canvas drawing), so the stack is drawn, scanned and sorted once per chunk instead of clearing and
scanning a 200 x 400 px canvas per mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .inputs import Lines


@dataclass(frozen=True)
class InstanceTable:
    """Instances of a chunk of frames, flat. Instance ``k`` belongs to ``group[k]`` (local frame x number of
    classes + class), owns the pixels ``rows/cols[starts[k] : starts[k] + sizes[k]]`` (row-major order) inside
    the box ``boxes[k]`` = (row min, col min, row max, col max), and has ``confidence[k]`` (predictions)."""

    group: np.ndarray
    starts: np.ndarray  # int64; rows and cols int32
    sizes: np.ndarray
    boxes: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.sizes)


def part_boxes(pix: np.ndarray, parts: Lines) -> np.ndarray:
    """(n, 4) int64 col min, row min, col max, row max of each part's pixel coordinates ``pix`` (col, row)."""
    if not len(parts):
        return np.zeros((0, 4), np.int64)
    lo = np.minimum.reduceat(pix, parts.starts, axis=0)
    hi = np.maximum.reduceat(pix, parts.starts, axis=0)
    return np.concatenate((lo, hi), axis=1).astype(np.int64)


def make_table(
    group: np.ndarray, sizes: np.ndarray, conf: np.ndarray, pixels: np.ndarray, width: int, conf_dtype: type
) -> InstanceTable:
    """The table of instances given in group order: ``sizes[k]`` pixels each in ``pixels`` (row * width + col,
    instance by instance, row-major inside one)."""
    sizes = sizes.astype(np.int64)
    starts = np.cumsum(sizes) - sizes
    pixels = pixels.astype(np.int32)  # a canvas has < 2^31 pixels
    rows = pixels // np.int32(width)
    cols = pixels - rows * np.int32(width)
    if not len(sizes):
        return InstanceTable(group, starts, sizes, np.zeros((0, 4), np.int64), rows, cols, conf.astype(conf_dtype))
    ends = starts + sizes - 1
    # rows ascend inside an instance (row-major pixel order)
    boxes = np.column_stack(
        (rows[starts], np.minimum.reduceat(cols, starts), rows[ends], np.maximum.reduceat(cols, starts))
    ).astype(np.int64)
    return InstanceTable(group.astype(np.int64), starts, sizes, boxes, rows, cols, conf.astype(conf_dtype))


def _row_bands(boxes: np.ndarray, first: np.ndarray, shape: tuple[int, int], pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Canvas rows [y0, y1) of each band (the parts ``first[b] .. first[b + 1] - 1``: their rows padded by
    ``pad``, on the canvas; empty for a band without parts) and where each band starts in a stack of them."""
    n_bands = len(first) - 1
    y0 = np.full(n_bands, shape[0], np.int64)
    y1 = np.zeros(n_bands, np.int64)
    some = first[1:] > first[:-1]
    if some.any():
        starts = first[:-1][some]
        y0[some] = np.minimum.reduceat(boxes[:, 1], starts) - pad
        y1[some] = np.maximum.reduceat(boxes[:, 3], starts) + pad + 1
    y0, y1 = np.maximum(y0, 0), np.minimum(y1, shape[0])
    heights = np.maximum(y1 - y0, 0)
    return np.column_stack((y0, y0 + heights)), np.cumsum(heights) - heights


def _per_band(flat: np.ndarray, bands: np.ndarray, band_start: np.ndarray, width: int) -> np.ndarray:
    """Pixel count of each band of a stack, from its non-zero pixels' flat indices (row-major: each band is
    one run of them)."""
    ends = np.searchsorted(flat, (band_start + (bands[:, 1] - bands[:, 0])) * width, side="left")
    return ends - np.concatenate(([0], ends[:-1]))


def _draw_bands(
    pix: np.ndarray,
    parts: Lines,
    idx: np.ndarray,
    band_of_part: np.ndarray,
    bands: np.ndarray,
    band_start: np.ndarray,
    colours: list[int],
    width: int,
    thickness: int,
    dtype: type[np.integer],
) -> np.ndarray:
    """Parts ``idx`` drawn in order, each into its band: a stack of full-width row bands of the canvas."""
    heights = bands[:, 1] - bands[:, 0]
    stack = np.zeros((int(heights.sum()), width), dtype)
    counts = parts.counts[idx]
    point, _ = _point_index(parts.starts[idx], counts)
    pts = pix[point]
    pts[:, 1] -= np.repeat(bands[band_of_part, 0], counts).astype(np.int32)
    ends = np.cumsum(counts).tolist()
    begin = 0
    top, bottom = band_start.tolist(), (band_start + heights).tolist()
    for end, band, colour in zip(ends, band_of_part.tolist(), colours):
        if bottom[band] > top[band]:
            view = stack[top[band] : bottom[band]]  # contiguous rows: OpenCV draws in place
            cv2.polylines(view, [pts[begin:end]], False, color=colour, thickness=thickness)
        begin = end
    return stack


def _point_index(first: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    starts = np.cumsum(counts) - counts
    return np.repeat(first - starts, counts) + np.arange(int(counts.sum())), starts


def _stack_pixels(stack: np.ndarray) -> np.ndarray:
    """Flat indices of the non-zero pixels of ``stack``, row-major (a scan of a boolean mask: ~5x faster than
    OpenCV's findNonZero on these dense stacks)."""
    return np.flatnonzero(stack != 0)


def draw_overwriting(
    pix: np.ndarray,
    parts: Lines,
    boxes: np.ndarray,
    idx: np.ndarray,
    frame: np.ndarray,
    n_frames: int,
    n_classes: int,
    line_conf: np.ndarray,
    conf_len: np.ndarray,
    shape: tuple[int, int],
    thickness: int,
    uint8_ids: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """P-MapNet's masks of a chunk of frames, one per frame and class: parts ``idx`` (frame by frame, class
    by class, rows in order; ``frame``: their frame in the chunk) drawn with ids 1, 2, ... counting on across
    the classes of a frame (saturating at 255 when ``uint8_ids``), later lines overwriting earlier ones.
    Each (frame, class) is drawn on the canvas rows its lines can touch, all in one stack.

    Returns, per instance (group by group, ascending ids): its group (frame * n_classes + class), pixel
    count and confidence ``line_conf[frame, min(id, conf_len[frame] - 1)]`` (float32), and the pixels
    (row * width + col) instance by instance, row-major."""
    empty = np.zeros(0, np.int64)
    if not len(idx):
        return empty, empty, np.zeros(0, np.float32), empty
    width = shape[1]
    band_of_part = frame * n_classes + parts.label[idx]  # ascending
    n_bands = n_frames * n_classes
    first = np.searchsorted(band_of_part, np.arange(n_bands + 1), side="left")
    bands, band_start = _row_bands(boxes[idx], first, shape, thickness + 2)
    ids = np.arange(len(idx)) - np.searchsorted(frame, frame, side="left") + 1
    colours = (np.minimum(ids, 255) if uint8_ids else ids).tolist()
    stack = _draw_bands(
        pix, parts, idx, band_of_part, bands, band_start, colours, width, thickness, np.uint8 if uint8_ids else np.int32
    )
    flat = _stack_pixels(stack)
    values = stack.reshape(-1)[flat]
    per_band = _per_band(flat, bands, band_start, width)
    span = 256 if uint8_ids else int(ids.max()) + 1
    small = n_bands * span < 2**15  # a 16-bit key sorts by radix
    band = np.repeat(np.arange(n_bands, dtype=np.int16 if small else np.int64), per_band)
    key = band * (np.int16(span) if small else span) + values.astype(np.int16 if small else np.int64)
    order = np.argsort(key, kind="stable")  # pixels grouped by (frame, class, id), row-major inside a group
    pixels = (flat + np.repeat((bands[:, 0] - band_start) * width, per_band))[order]  # stack -> canvas
    counts = np.bincount(key)
    present = np.flatnonzero(counts)
    group, value = present // span, present % span
    inst_frame = group // n_classes
    conf = line_conf[inst_frame, np.minimum(value, conf_len[inst_frame] - 1)]
    return group, counts[present], conf.astype(np.float32), pixels


def draw_separately(
    pix: np.ndarray,
    parts: Lines,
    boxes: np.ndarray,
    idx: np.ndarray,
    frame: np.ndarray,
    n_classes: int,
    conf_of_part: np.ndarray,
    shape: tuple[int, int],
    thickness: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each part of ``idx`` (``frame``: its frame in the chunk) drawn alone (``pmapnet-fixed``: no
    overwriting, no id limit), on the canvas rows it can touch; parts without a pixel on the canvas are left
    out. Returns, per instance (in part order): its group (frame * n_classes + class), pixel count and
    confidence, and the pixels (row * width + col), instance by instance, row-major."""
    empty = np.zeros(0, np.int64)
    if not len(idx):
        return empty, empty, np.zeros(0), empty
    width = shape[1]
    own = np.arange(len(idx))
    bands, band_start = _row_bands(boxes[idx], np.arange(len(idx) + 1), shape, thickness + 2)
    stack = _draw_bands(pix, parts, idx, own, bands, band_start, [1] * len(idx), width, thickness, np.uint8)
    flat = _stack_pixels(stack)  # row-major: part by part
    sizes = _per_band(flat, bands, band_start, width)
    pixels = flat + np.repeat((bands[:, 0] - band_start) * width, sizes)  # stack -> canvas
    drawn = sizes > 0
    group = frame * n_classes + parts.label[idx]
    return group[drawn], sizes[drawn], np.asarray(conf_of_part)[drawn], pixels
