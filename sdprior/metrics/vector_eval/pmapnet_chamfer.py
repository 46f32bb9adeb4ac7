"""Step 6-7 of P-MapNet's protocol for a chunk of frames: the one-directional pixel Chamfer distance
prediction -> GT and the pixel IoU of every (prediction, GT) pair of the same frame and class that can
matter.

CD(p, g) = mean over p's pixels of the Euclidean distance to the nearest pixel of g, times the resolution.
Only a pair with CD below the largest threshold can ever be taken by the matching (a larger CD stops the
walk and P-MapNet clips it to the threshold), so a pair proven to lie above it gets CD = +inf, in two
exact, cheap steps before any distance is computed:

1. boxes farther apart than the largest threshold (every pixel is farther than that);
2. a lower bound of the mean: every pixel's distance to g's pixel box (which holds every pixel of g) is at
   least max(row gap, column gap) to the box; summed in closed form over the runs of consecutive pixels of
   each row of p (a few runs per instance instead of hundreds of pixels), in integers.

Every other pair reads its distances from one exact Euclidean distance transform per GT instance
(OpenCV's ``DIST_MASK_PRECISE``), on the box that holds the instance and the pixels of its remaining
predictions. OpenCV's float32 square root there is off by up to 1 ulp, depending on where a pixel lies in
its SIMD lane (so on the crop): each distance is rounded back to the correctly rounded float32 of the exact
distance, sqrt(d2) with d2 = rint(v * v) the exact integer squared distance, which makes the result
independent of crops. The mean is the float64 sum of those float32 values, which is exact (their
granularity, 2^-23, leaves room for any sum of < 2^19 pixels), divided by the pixel count.

Hand-written rather than ``torch.cdist`` on every pixel pair (P-MapNet), which is ~1e3 times the work.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from .pmapnet_raster import InstanceTable

#: squared distances below this are recovered exactly from OpenCV's float32 distances (error < 2^-22 d2 < 0.5)
_EXACT_D2_LIMIT = 2**21


@dataclass(frozen=True)
class Pairs:
    """Pairs (pred ``i``, GT ``j``: indices into the chunk's tables) that may be matched, in (group, pred,
    GT) order (row-major inside a group), with their float32 CD (metres) and float32 pixel IoU."""

    i: np.ndarray
    j: np.ndarray
    cd: np.ndarray
    iou: np.ndarray

    def __len__(self) -> int:
        return len(self.i)


def _gather(first: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``first[k] .. first[k] + sizes[k] - 1`` of every segment ``k``, concatenated (int32: a chunk's
    arrays stay far below 2^31 elements), and each segment's start in that concatenation."""
    starts = np.cumsum(sizes) - sizes
    return np.repeat((first - starts).astype(np.int32), sizes) + np.arange(int(sizes.sum()), dtype=np.int32), starts


def all_pairs(pred: InstanceTable, gt: InstanceTable, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (pred, GT) pair of the same group, in (group, pred, GT) order."""
    pc = np.bincount(pred.group, minlength=n_groups)
    gc = np.bincount(gt.group, minlength=n_groups)
    pf, gf = np.cumsum(pc) - pc, np.cumsum(gc) - gc
    n = pc * gc
    group = np.repeat(np.arange(n_groups), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    width = gc[group]
    return pf[group] + k // width, gf[group] + k % width


def _runs(table: InstanceTable) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Runs of consecutive pixels of a row of each instance: (row, first col, last col) per run, and each
    instance's first run and run count."""
    rows, cols = table.rows, table.cols
    new = np.ones(len(rows), dtype=bool)
    new[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1] + 1)
    new[table.starts] = True
    begin = np.flatnonzero(new)
    length = np.diff(np.append(begin, len(rows)))
    first = np.searchsorted(begin, table.starts)
    count = np.diff(np.append(first, len(begin)))
    return rows[begin], cols[begin], cols[begin] + length - 1, first, count


def _lower_bound_sums(pred: InstanceTable, gt: InstanceTable, pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """(n,) float64: for each pair, the sum over the prediction's pixels of max(row gap, column gap) to the
    GT's pixel box, a lower bound of the sum of their distances to the GT's pixels (pixels)."""
    run_row, run_a, run_b, run_first, run_count = _runs(pred)
    idx, seg_start = _gather(run_first[pi], run_count[pi])
    n_runs = run_count[pi]
    box = gt.boxes[pj]
    r0, c0, r1, c1 = (np.repeat(box[:, k], n_runs) for k in range(4))
    row, a, b = run_row[idx], run_a[idx], run_b[idx]
    dr = np.maximum(np.maximum(r0 - row, row - r1), 0)
    # columns x of [a, b]: max(dr, dc(x)) is dr for c0 - dr <= x <= c1 + dr, c0 - x left of it, x - c1 right
    lo, hi = np.maximum(a, c0 - dr), np.minimum(b, c1 + dr)
    total = dr * np.maximum(hi - lo + 1, 0)
    e = np.minimum(b, c0 - dr - 1)
    n_left = np.maximum(e - a + 1, 0)
    total += n_left * (2 * c0 - a - e) // 2 * (n_left > 0)
    s = np.maximum(a, c1 + dr + 1)
    n_right = np.maximum(b - s + 1, 0)
    total += n_right * (s + b - 2 * c1) // 2 * (n_right > 0)
    return np.add.reduceat(total, seg_start).astype(np.float64) if len(total) else np.zeros(len(pi))


def pair_distances(
    pred: InstanceTable,
    gt: InstanceTable,
    n_groups: int,
    resolution: float,
    max_threshold: float,
    shape: tuple[int, int],
) -> Pairs:
    """CD and IoU of every pair of the same group that may have a CD below ``max_threshold`` (metres)."""
    empty = Pairs(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32))
    if not len(pred) or not len(gt):
        return empty
    pi, pj = all_pairs(pred, gt, n_groups)
    bp, bg = pred.boxes[pi], gt.boxes[pj]
    gap_r = np.maximum(np.maximum(bp[:, 0] - bg[:, 2], bg[:, 0] - bp[:, 2]), 0)
    gap_c = np.maximum(np.maximum(bp[:, 1] - bg[:, 3], bg[:, 1] - bp[:, 3]), 0)
    near = np.hypot(gap_r, gap_c) * resolution <= max_threshold + 1e-6
    pi, pj = pi[near], pj[near]
    if not len(pi):
        return empty
    # the mean distance of a pair whose lower bound reaches the threshold (with a margin far above float32
    # rounding) cannot fall below it
    limit_px = max_threshold / resolution * (1.0 + 1e-6)
    keep = _lower_bound_sums(pred, gt, pi, pj) < limit_px * pred.sizes[pi]
    pi, pj = pi[keep], pj[keep]
    if not len(pi):
        return empty
    return _exact(pred, gt, pi, pj, resolution, shape)


def _exact(
    pred: InstanceTable, gt: InstanceTable, pi: np.ndarray, pj: np.ndarray, resolution: float, shape: tuple[int, int]
) -> Pairs:
    """Exact CD and IoU of the pairs (pi, pj): one distance transform per GT instance."""
    js, slot = np.unique(pj, return_inverse=True)
    slot = slot.reshape(-1)
    bp = pred.boxes[pi]
    # the crop of each GT instance: its box and the boxes of its predictions
    order = np.argsort(slot, kind="stable")
    firsts = _firsts(slot)
    r0 = np.minimum(gt.boxes[js, 0], np.minimum.reduceat(bp[order, 0], firsts))
    c0 = np.minimum(gt.boxes[js, 1], np.minimum.reduceat(bp[order, 1], firsts))
    r1 = np.maximum(gt.boxes[js, 2], np.maximum.reduceat(bp[order, 2], firsts)) + 1
    c1 = np.maximum(gt.boxes[js, 3], np.maximum.reduceat(bp[order, 3], firsts)) + 1
    heights, widths = r1 - r0, c1 - c0
    areas = heights * widths
    offsets = np.cumsum(areas) - areas
    base = offsets - r0 * widths - c0  # pixel (r, c) of crop k is base[k] + r * widths[k] + c in the buffers
    # every crop in one buffer: 1, with 0 on its GT instance's pixels
    src = np.ones(int(areas.sum()), np.uint8)
    g_pix, _ = _gather(gt.starts[js], gt.sizes[js])
    g_n = gt.sizes[js]
    base32, widths32 = base.astype(np.int32), widths.astype(np.int32)
    src[np.repeat(base32, g_n) + gt.rows[g_pix] * np.repeat(widths32, g_n) + gt.cols[g_pix]] = 0
    dists = np.empty(len(src), np.float32)
    for a, h, w in zip(offsets.tolist(), heights.tolist(), widths.tolist()):  # one transform per GT instance
        out = dists[a : a + h * w].reshape(h, w)
        got = cv2.distanceTransform(src[a : a + h * w].reshape(h, w), cv2.DIST_L2, cv2.DIST_MASK_PRECISE, dst=out)
        if got is not out:
            out[...] = got
    # every pixel of every pair's prediction, gathered at once
    n_pix = pred.sizes[pi]
    pix, pair_start = _gather(pred.starts[pi], n_pix)
    flat = np.repeat(base32[slot], n_pix) + pred.rows[pix] * np.repeat(widths32[slot], n_pix) + pred.cols[pix]
    v = dists[flat]
    exact, zero = _exact_values(v, shape)
    mean = np.add.reduceat(exact, pair_start) / n_pix
    cd = mean.astype(np.float32) * np.float32(resolution)
    inter = np.add.reduceat(zero, pair_start, dtype=np.int64)
    union = n_pix + gt.sizes[pj] - inter
    iou = inter.astype(np.float32) / (union + 1e-7).astype(np.float32)
    return Pairs(pi, pj, cd, iou)


def _exact_values(v: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's float32 distances ``v`` as the correctly rounded float32 of the exact distances (as float64),
    and where they are 0. The exact squared distance is an integer: rint(v * v), exact while its error
    (< 2^-22 d2, plus float32 rounding) stays below 1/2; on a canvas larger than that allows, ``v`` as is."""
    max_d2 = (shape[0] - 1) ** 2 + (shape[1] - 1) ** 2
    if max_d2 < 2**20:
        d2 = np.rint(v * v).astype(np.int32)
    elif max_d2 < _EXACT_D2_LIMIT:
        d2 = np.rint(v.astype(np.float64) ** 2).astype(np.int32)
    else:
        return v.astype(np.float64), v == 0
    return _sqrt_table(max_d2)[d2], d2 == 0


@functools.lru_cache(maxsize=4)
def _sqrt_table(max_d2: int) -> np.ndarray:
    """sqrt(k) for k = 0..max_d2, correctly rounded to float32 (a double's rounding of sqrt to float32 is the
    correctly rounded float32), as float64."""
    return np.sqrt(np.arange(max_d2 + 1, dtype=np.float64)).astype(np.float32).astype(np.float64)


def _firsts(slot: np.ndarray) -> np.ndarray:
    """Where each slot's run starts in ``slot`` sorted (every slot 0..n-1 is present)."""
    counts = np.bincount(slot)
    return np.cumsum(counts) - counts
