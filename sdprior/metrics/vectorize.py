"""Masks → polylines: thin a binary mask to a 1-pixel skeleton and trace it into polylines.

Thinning is Zhang & Suen's (1984) parallel algorithm. Each sub-iteration computes every pixel's
8-neighbourhood code with one ``cv2.filter2D`` and looks the deletion rule up in a 256-entry table
(``cv2.LUT``); OpenCV's thinning lives in ``cv2.ximgproc`` (opencv-contrib), which is not a dependency,
and scikit-image would be a new one, hence these few lines.

Tracing works on the skeleton's pixel graph: 4-neighbours are linked, a diagonal neighbour only when no
4-neighbour shared by both pixels is set (so staircases are paths, not triangles). Polylines run between
*nodes* (end pixels, degree 1, and junction pixels, degree ≥ 3); rings without a node become closed
polylines (first point repeated last). Spurs (a branch from a junction to an end pixel of at most
``spur_px`` pixels, typical thinning noise) are removed before the final trace, and polylines of fewer
than ``min_pixels`` pixels are dropped.

Pixel (row i, column j) becomes the ego point of its centre (x forward, y left, metres), see
:meth:`sdprior.grid.EgoGrid.pixel_to_ego`. OpenCV is imported on first use (``import sdprior`` does not
load it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import settings
from ..errors import ShapeMismatchError
from .defaults import DEFAULT_MIN_PIXELS, DEFAULT_SPUR_PX
from .inputs import ArrayOrTensor, raster_grid, to_numpy

# Neighbour k (bit k of a neighbourhood code): N, NE, E, SE, S, SW, W, NW (Zhang-Suen's P2..P9).
_OFFSETS = np.array([(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)])
# filter2D correlates: weight at kernel[1 + di, 1 + dj] picks up the neighbour at offset (di, dj).
_KERNEL = np.zeros((3, 3), np.float32)
for _k, (_di, _dj) in enumerate(_OFFSETS):
    _KERNEL[1 + _di, 1 + _dj] = 1 << _k


def _tables() -> tuple[np.ndarray, ...]:
    codes = np.arange(256)
    bits = (codes[:, None] >> np.arange(8)) & 1
    p2, p3, p4, p5, p6, p7, p8, p9 = bits.T
    count = bits.sum(axis=1)
    transitions = ((bits == 0) & (np.roll(bits, -1, axis=1) == 1)).sum(axis=1)  # 0→1 in P2..P9,P2
    base = (count >= 2) & (count <= 6) & (transitions == 1)
    first = base & (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
    second = base & (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
    # graph edges: 4-neighbours always; a diagonal only if neither adjacent 4-neighbour is set
    orth = p2 | p4 << 2 | p6 << 4 | p8 << 6
    ne = p3 & ~(p2 | p4) & 1
    se = p5 & ~(p4 | p6) & 1
    sw = p7 & ~(p6 | p8) & 1
    nw = p9 & ~(p8 | p2) & 1
    edges = orth | ne << 1 | se << 3 | sw << 5 | nw << 7
    popcount = count
    lowbit = np.array([(c & -c).bit_length() - 1 if c else -1 for c in range(256)])
    return (first.astype(np.uint8), second.astype(np.uint8), edges.astype(np.uint8), popcount.astype(np.int8), lowbit)


_ZS_FIRST, _ZS_SECOND, _EDGES, _POPCOUNT, _LOWBIT = _tables()


def _codes(img01: np.ndarray) -> np.ndarray:
    """8-neighbourhood code of every pixel of a 0/1 uint8 image (outside the image counts as 0)."""
    import cv2

    return cv2.filter2D(img01, cv2.CV_8U, _KERNEL, borderType=cv2.BORDER_CONSTANT)


def thin(mask: ArrayOrTensor) -> np.ndarray:
    """Zhang-Suen skeleton (bool, same shape) of a 2-D binary mask; non-zero is foreground."""
    import cv2

    m = to_numpy(mask)
    if m.ndim != 2:
        raise ShapeMismatchError(f"thin expects a 2-D mask; got shape {m.shape}")
    out = np.zeros(m.shape, dtype=bool)
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return out
    cols = np.flatnonzero(m.any(axis=0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    img = np.zeros((r1 - r0 + 2, c1 - c0 + 2), np.uint8)  # crop with a 1-px empty margin
    img[1:-1, 1:-1] = m[r0:r1, c0:c1] != 0
    # the two sub-iterations alternate until two in a row delete nothing: the image is then a fixed point
    # of both (the same as stopping after a whole iteration without change, one sub-iteration sooner at times)
    idle, step = 0, 0
    while idle < 2:
        delete = cv2.LUT(_codes(img), _ZS_SECOND if step % 2 else _ZS_FIRST)
        np.bitwise_and(delete, img, out=delete)
        if cv2.countNonZero(delete):
            img ^= delete
            idle = 0
        else:
            idle += 1
        step += 1
    out[r0:r1, c0:c1] = img[1:-1, 1:-1].astype(bool)
    return out


def _walk_all(skel: np.ndarray) -> tuple[list[list[int]], bytes, int]:
    """Trace a padded 0/1 skeleton into flat-index paths; also return degrees and the row stride."""
    import cv2

    stride = skel.shape[1]
    edges = (cv2.LUT(_codes(skel), _EDGES) * skel).ravel()
    degree_arr = _POPCOUNT[edges]
    pixels = np.flatnonzero(skel.ravel())
    # the walk is sequential: plain Python containers are much faster than numpy scalars here
    degree = degree_arr.astype(np.uint8).tobytes()
    remaining = bytearray(edges.tobytes())  # unvisited edges, cleared on both ends as we walk
    offsets = (_OFFSETS[:, 0] * stride + _OFFSETS[:, 1]).tolist()
    lowbit = _LOWBIT.tolist()
    paths: list[list[int]] = []

    def walk(start: int) -> list[int]:
        path, cur = [start], start
        while True:
            k = lowbit[remaining[cur]]
            nxt = cur + offsets[k]
            remaining[cur] &= ~(1 << k) & 0xFF
            remaining[nxt] &= ~(1 << ((k + 4) & 7)) & 0xFF
            path.append(nxt)
            if degree[nxt] != 2 or not remaining[nxt]:
                return path
            cur = nxt

    for p in pixels[degree_arr[pixels] != 2].tolist():
        if degree[p] == 0:
            paths.append([p])
        while remaining[p]:
            path = walk(p)
            if len(path) == 2 and degree[path[0]] >= 3 and degree[path[1]] >= 3:
                continue  # a link inside a junction cluster, not a line
            paths.append(path)
    for p in pixels.tolist():  # what is left are rings: every pixel of degree 2
        if remaining[p]:
            paths.append(walk(p))
    return paths, degree, stride


def trace_skeleton(
    skeleton: ArrayOrTensor, spur_px: int = DEFAULT_SPUR_PX, min_pixels: int = DEFAULT_MIN_PIXELS
) -> list[np.ndarray]:
    """Polylines of a 1-pixel skeleton (2-D, non-zero = on), as (K, 2) int arrays of (row, column).

    Spurs of at most ``spur_px`` pixels are pruned first; polylines with fewer than ``min_pixels``
    distinct pixels are dropped. Closed rings repeat their first pixel at the end.
    """
    s = to_numpy(skeleton)
    rows = np.flatnonzero(s.any(axis=1))
    if rows.size == 0:
        return []
    cols = np.flatnonzero(s.any(axis=0))
    r0, c0 = rows[0], cols[0]
    crop = s[r0 : rows[-1] + 1, c0 : cols[-1] + 1]
    skel = np.zeros((crop.shape[0] + 2, crop.shape[1] + 2), np.uint8)  # 1-px empty margin
    skel[1:-1, 1:-1] = crop != 0
    paths, degree, stride = _walk_all(skel)
    if spur_px > 0:
        flat = skel.ravel()
        pruned = False
        for path in paths:
            ends = degree[path[0]], degree[path[-1]]
            if len(path) - 1 <= spur_px and sorted(ends)[0] == 1 and max(ends) >= 3:
                spur = path[:-1] if ends[1] >= 3 else path[1:]
                flat[spur] = 0
                pruned = True
        if pruned:
            paths, degree, stride = _walk_all(skel)
    out = []
    for path in paths:
        n_distinct = len(path) - (1 if len(path) > 2 and path[0] == path[-1] else 0)
        if n_distinct < min_pixels:
            continue
        idx = np.asarray(path)
        out.append(np.stack([idx // stride + (r0 - 1), idx % stride + (c0 - 1)], axis=1))
    return out


def mask_to_pixel_paths(
    mask: ArrayOrTensor, spur_px: int = DEFAULT_SPUR_PX, min_pixels: int = DEFAULT_MIN_PIXELS
) -> list[np.ndarray]:
    """Thin a 2-D binary mask and trace it: (K, 2) int (row, column) polylines."""
    return trace_skeleton(thin(mask), spur_px=spur_px, min_pixels=min_pixels)


def mask_to_polylines(
    mask: ArrayOrTensor,
    range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
    resolution: float | None = None,
    spur_px: int = DEFAULT_SPUR_PX,
    min_pixels: int = DEFAULT_MIN_PIXELS,
) -> list[np.ndarray]:
    """Polylines (list of (K, 2) float64, ego metres: x forward, y left) of a 2-D binary class mask.

    ``range_m`` = (X forward, Y lateral) metres of the patch; ``resolution`` m/px (None: X / W).
    """
    m = to_numpy(mask)
    grid = raster_grid(m.shape, range_m, resolution)
    return [grid.pixel_to_ego(p[:, 0], p[:, 1]) for p in mask_to_pixel_paths(m, spur_px, min_pixels)]


def instance_pixel_paths(
    ids: ArrayOrTensor, spur_px: int = DEFAULT_SPUR_PX, min_pixels: int = DEFAULT_MIN_PIXELS
) -> dict[int, list[np.ndarray]]:
    """Instance-id mask (2-D int, 0 = background) → id → the (row, column) polylines of that instance.

    Each instance is thinned and traced on its own, so touching instances stay apart. An instance
    whose skeleton branches has several polylines (its parts); one too small to trace (fewer than
    ``min_pixels`` skeleton pixels) falls back to its skeleton pixels as one polyline.
    """
    a = to_numpy(ids)
    out: dict[int, list[np.ndarray]] = {}
    for value in np.unique(a[a != 0]).tolist():
        rows, cols = np.nonzero(a == value)
        r0, c0 = rows.min(), cols.min()
        crop = np.zeros((rows.max() - r0 + 1, cols.max() - c0 + 1), bool)
        crop[rows - r0, cols - c0] = True
        skel = thin(crop)
        parts = trace_skeleton(skel, spur_px=spur_px, min_pixels=min_pixels)
        if not parts:
            sr, sc = np.nonzero(skel) if skel.any() else (rows - r0, cols - c0)
            parts = [np.stack([sr, sc], axis=1)]
        out[int(value)] = [p + np.array([r0, c0]) for p in parts]
    return out


def instance_mask_to_polylines(
    ids: ArrayOrTensor,
    range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
    resolution: float | None = None,
    spur_px: int = DEFAULT_SPUR_PX,
    min_pixels: int = DEFAULT_MIN_PIXELS,
) -> dict[int, list[np.ndarray]]:
    """Instance-id mask → id → list of polyline parts (each (K, 2) float64, ego metres)."""
    a = to_numpy(ids)
    grid = raster_grid(a.shape, range_m, resolution)
    return {
        k: [grid.pixel_to_ego(p[:, 0], p[:, 1]) for p in parts]
        for k, parts in instance_pixel_paths(a, spur_px, min_pixels).items()
    }
