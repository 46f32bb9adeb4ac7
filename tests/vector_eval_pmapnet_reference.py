"""The P-MapNet protocols' implementation before the speed-up of issue 17 (commit 57202c0), kept verbatim
(imports made absolute; with ``inputs.clip_parts`` as it was then) as the reference that ``tests/test_vector_eval_pmapnet_fast.py`` and
``benchmarks/vector_eval.py --reference`` compare the current one with: the same results, digit for digit.

Its docstring as it was:

P-MapNet's vector AP, step by step as its code does it (P-MapNet ``b8b4cf2``: ``rasterize.py`` =
``data_osm/rasterize.py``, ``AP.py`` = ``tools/evaluation/AP.py``), and :data:`FIXED`, the same protocol
with each step that is a bug corrected (``--protocol pmapnet-fixed``).

1. Canvas ``(int(Y / r), int(X / r))`` at resolution ``r`` (60 x 30 m: 0.15 m, 200 x 400 px;
   ``config/nusc/sd_prior/sd_60m.py``), line thickness 5 px.
2. GT rows cut to the patch, one vector per part, resampled every 1 m from the start with
   ``np.arange(0, L, 1)`` (``data_osm/vector_map.py:278-294``): the last < 1 m is lost and a part shorter
   than 1 m (one point) vanishes (``pts_num >= 2``, rasterize.py:229). PRED rows as given.
3. Per frame, per class in class order, rows in file order (rasterize.py:43-69, 222-240): cut to the
   patch; a non-empty cut appends the row's confidence; each part is drawn with ``cv2.polylines`` at
   pixel ``int32((x + X/2) * (W/X)), int32((y + Y/2) * (H/Y))`` (truncation), id = a counter over all
   classes of the frame, into a uint8 mask (ids saturate at 255, later lines overwrite earlier ones).
4. Confidence of id ``k`` = the k-th appended confidence (padding -1 up to 300, dataset.py:41): one
   confidence per *line* but one id per *part*, so after a line cut into two parts every later id takes
   the next line's confidence.
5. Instances: each id of a class mask; its points are its pixels x r, float32 (AP.py:5-20).
6. CD(pred, gt) = min(mean over pred pixels of the distance to the nearest GT pixel, threshold)
   (one-directional, chamfer_distance.py:4-20); IoU = pixel IoU (AP.py:58-68; a 600 x 800 canvas).
7. Matching per threshold (AP.py:70-90): repeatedly the smallest CD (first in row-major order); stop
   when it is >= threshold; a match when IoU >= 0.1; either way the row and the column are blanked.
8. List: matches, then unmatched predictions (FP) by id; sorted by confidence **ascending**, stably
   (AP.py:92-108, 173-203); precision TP / (TP + FP), recall TP / num_gt (float32; NaN without GT).
9. Recall-sorted envelope, AP = mean over ``torch.linspace(0.1, 1, 10)`` (float32) of the precision at
   the first recall >= r, else 0 (AP.py:206-225).
10. Per frame and class (skipped when neither side has an instance), AP summed in float32 and divided by
    the count of frames (AP.py:113-143, evaluate_json.py:68); a class absent everywhere is NaN.

What our code cannot reproduce digit for digit, and why: distances are exact Euclidean distances
(OpenCV's exact distance transform, float32) where ``torch.cdist`` uses a float32 matrix-product form
above 25 points whose rounding (~1e-2 m at 60 m coordinates) depends on the GPU's BLAS; a line cut into
a collection of lines and points (touching a patch corner) has its lines drawn, where P-MapNet's code
fails.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError
from sdprior.metrics.vector_eval.inputs import (
    EvalInputs,
    Lines,
    VectorEvalWarning,
    interpolate,
    lines_from_arrays,
    lines_from_geoms,
)

_LINE_TYPES = (1, 2)  # LineString, LinearRing


def clip_parts(lines: Lines, box: tuple[float, float, float, float]) -> tuple[Lines, np.ndarray]:
    """``inputs.clip_parts`` as it was (every line through shapely's intersection)."""
    if not len(lines):
        return lines, np.zeros(0, dtype=bool)
    cut = shapely.intersection(lines.geoms(), shapely.box(*box))
    non_empty = ~shapely.is_empty(cut)
    parts, owner = shapely.get_parts(cut, return_index=True)
    parts, inner = shapely.get_parts(parts, return_index=True)  # a collection of lines and points
    owner = owner[inner]
    keep = np.isin(shapely.get_type_id(parts), _LINE_TYPES) & ~shapely.is_empty(parts)
    parts, owner = parts[keep], owner[keep]
    out = lines_from_geoms(parts, lines.frame[owner], lines.label[owner], lines.score[owner], lines.row[owner])
    two = out.counts >= 2
    return (out if two.all() else out.select(two)), non_empty


#: ``torch.linspace(0.1, 1, 10)`` as float32 values (evaluate_json.py:14): the 7th is 0.70000005
SAMPLED_RECALLS = np.array(
    [
        float.fromhex(h)
        for h in (
            "0x1.99999ap-4",
            "0x1.999998p-3",
            "0x1.333332p-2",
            "0x1.999998p-2",
            "0x1.fffffep-2",
            "0x1.333334p-1",
            "0x1.666668p-1",
            "0x1.99999ap-1",
            "0x1.ccccccp-1",
            "0x1.0p+0",
        )
    ],
    dtype=np.float32,
)
#: P-MapNet's hard-coded IoU canvas (AP.py:60): a larger canvas fails in its code
IOU_CANVAS = (600, 800)


@dataclass(frozen=True)
class PMapNetOptions:
    """One variant of the protocol. :data:`FAITHFUL` is P-MapNet's code; :data:`FIXED` corrects its bugs:

    ``gt_resample_m``     GT resampled every 1 m from the start, the last < 1 m lost (fixed: None, as given)
    ``uint8_ids``         instance ids saturate at 255 (fixed: no limit)
    ``overwrite``         later lines overwrite earlier ones in the mask (fixed: each instance keeps its pixels)
    ``line_confidence``   one confidence per line, ids per part (fixed: each part gets its line's score)
    ``blank_failed_gate`` a pair with CD < threshold failing the IoU gate still blanks its row and column
                          (fixed: such a pair is no candidate; both stay available)
    ``ascending``         PR curve over confidences in ascending order (fixed: descending)
    ``float32_recalls``   recalls sampled at float32 linspace values (fixed: exactly k/10)
    """

    name: str
    gt_resample_m: float | None = 1.0
    uint8_ids: bool = True
    overwrite: bool = True
    line_confidence: bool = True
    blank_failed_gate: bool = True
    ascending: bool = True
    float32_recalls: bool = True
    thickness_px: int = 5
    iou_gate: float = 0.1
    max_line_count: int = 300


FAITHFUL = PMapNetOptions("pmapnet")
FIXED = PMapNetOptions(
    "pmapnet-fixed",
    gt_resample_m=None,
    uint8_ids=False,
    overwrite=False,
    line_confidence=False,
    blank_failed_gate=False,
    ascending=False,
    float32_recalls=False,
)


def canvas_shape(range_m: tuple[float, float], resolution: float) -> tuple[int, int]:
    """(H, W) = (int(Y / r), int(X / r)), P-MapNet's canvas (data_osm/dataset.py:23-31)."""
    h, w = int(range_m[1] / resolution), int(range_m[0] / resolution)
    if h < 1 or w < 1:
        raise ConfigError(f"resolution {resolution:g} m is coarser than the patch range_m {range_m}")
    return h, w


def resample_step(lines: Lines, step: float) -> Lines:
    """Each line at ``np.arange(0, L, step)`` (P-MapNet's GT sampling); lines left with < 2 points go."""
    lengths = lines.lengths()
    n = np.ceil(np.maximum(lengths, 0.0) / step).astype(np.int64)
    n = np.where(lengths > 0, n, 0)
    # np.arange(0, L, step) has ceil(L / step) values k * step; the last is < L
    owner = np.repeat(np.arange(len(lines)), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    distances = k * step
    over = distances >= lengths[owner]  # ceil rounding up on an exact multiple: np.arange stops before L
    keep_pts = ~over
    pts = interpolate(lines, distances[keep_pts], owner[keep_pts])
    owner = owner[keep_pts]
    counts = np.bincount(owner, minlength=len(lines))
    keep = counts >= 2
    splits = np.split(pts, np.cumsum(counts)[:-1])
    arrays = [splits[i] for i in np.flatnonzero(keep)]
    return lines_from_arrays(arrays, lines.frame[keep], lines.label[keep], lines.score[keep], lines.row[keep])


@dataclass
class _Instances:
    """The instances of one class of one frame: pixel sets (rows, cols) and, for predictions, confidences."""

    pixels: list[tuple[np.ndarray, np.ndarray]]
    confidence: np.ndarray
    #: (n, 4) row min, col min, row max, col max of each pixel set
    boxes: np.ndarray


def _pixel_coords(points: np.ndarray, range_m: tuple[float, float], shape: tuple[int, int]) -> np.ndarray:
    """P-MapNet's pixel maths: translate then scale (shapely's affine), then int32 truncation."""
    h, w = shape
    col = (points[:, 0] + range_m[0] / 2.0) * (w / range_m[0])
    row = (points[:, 1] + range_m[1] / 2.0) * (h / range_m[1])
    return np.column_stack((col, row)).astype(np.int32)


def _draw_frame(
    pix: np.ndarray,
    parts: Lines,
    idx: np.ndarray,
    cut_rows: np.ndarray,
    cut_scores: np.ndarray,
    shape: tuple[int, int],
    opts: PMapNetOptions,
) -> list[_Instances]:
    """Rasterise one frame's parts ``idx`` (class by class, rows in order; ``pix``: the int32 pixel
    coordinates of every point of ``parts``) into per-class instances.

    ``cut_rows`` / ``cut_scores``: the rows of the frame whose cut is non-empty (in class, then row order)
    with their scores: P-MapNet appends one confidence per such row."""
    out: list[_Instances] = []
    line_conf = np.full(max(opts.max_line_count, len(cut_scores) + 1), -1.0, np.float32)
    line_conf[1 : len(cut_scores) + 1] = cut_scores
    labels = parts.label[idx]
    counter = 1
    width = shape[1]
    for c in range(len(CLASSES)):
        mine = idx[labels == c]
        if opts.overwrite:
            mask = np.zeros(shape, np.uint8 if opts.uint8_ids else np.int32)
            for k in mine:
                start = parts.starts[k]
                pts = pix[start : start + parts.counts[k]]
                color = min(counter, 255) if opts.uint8_ids else counter
                cv2.polylines(mask, [pts], False, color=int(color), thickness=opts.thickness_px)
                counter += 1
            flat = mask.reshape(-1)
            nz = np.flatnonzero(flat)
            ids = flat[nz]
            order = np.argsort(ids, kind="stable")
            nz, ids = nz[order], ids[order]
            uniq, first = np.unique(ids, return_index=True)
            bounds = np.append(first, len(ids))
            rows, cols = nz // width, nz % width
            pixels = [(rows[a:b], cols[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
            boxes = np.zeros((len(uniq), 4), np.int64)
            if len(uniq):  # rows ascend inside a group (flat order kept by the stable sort)
                boxes[:, 0], boxes[:, 2] = rows[first], rows[bounds[1:] - 1]
                boxes[:, 1] = np.minimum.reduceat(cols, first)
                boxes[:, 3] = np.maximum.reduceat(cols, first)
            conf = line_conf[np.minimum(uniq.astype(np.int64), len(line_conf) - 1)]
            out.append(_Instances(pixels, conf.astype(np.float32), boxes))
        else:
            score_of_row = dict(zip(cut_rows.tolist(), cut_scores.tolist()))
            pixels, conf_list = [], []
            for k in mine:
                start = parts.starts[k]
                own = _own_pixels(pix[start : start + parts.counts[k]], shape, opts.thickness_px)
                if len(own[0]):
                    pixels.append(own)
                    conf_list.append(score_of_row.get(int(parts.row[k]), -1.0))
            boxes = np.array([[p[0][0], p[1].min(), p[0][-1], p[1].max()] for p in pixels], dtype=np.int64).reshape(
                -1, 4
            )
            out.append(_Instances(pixels, np.asarray(conf_list, dtype=np.float64), boxes))
    return out


def _own_pixels(pts: np.ndarray, shape: tuple[int, int], thickness: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixels one polyline covers on the canvas, drawn alone in a crop around it."""
    pad = thickness
    lo = pts.min(axis=0) - pad
    hi = pts.max(axis=0) + pad
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]) + 1, shape[1]), min(int(hi[1]) + 1, shape[0])
    if x1 <= x0 or y1 <= y0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    crop = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.polylines(crop, [pts - np.array([x0, y0], np.int32)], False, color=1, thickness=thickness)
    rows, cols = np.nonzero(crop)
    return rows + y0, cols + x0


def _bboxes(instances: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(n, 4) row min, col min, row max, col max of each pixel set."""
    return np.array([[p[0].min(), p[1].min(), p[0].max(), p[1].max()] for p in instances], dtype=np.int64)


def pair_matrices(
    pred: list[tuple[np.ndarray, np.ndarray]],
    gt: list[tuple[np.ndarray, np.ndarray]],
    resolution: float,
    max_threshold: float,
    boxes: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(P, G) float32 one-directional Chamfer distance pred -> GT (metres; +inf where it is surely above the
    largest threshold) and float32 pixel IoU of every pair (``boxes``: the pixel sets' boxes, if known).

    The distance of a pred pixel to a GT instance is read from an exact Euclidean distance transform of
    that GT instance, computed on a crop holding the instance and every prediction near it: a pair whose
    boxes are farther apart than the largest threshold has a mean distance above it, so it is not computed.
    (Hand-written rather than ``torch.cdist`` on every pixel pair, which is ~1e3 times the work.)
    """
    cd = np.full((len(pred), len(gt)), np.inf, dtype=np.float32)
    iou = np.zeros((len(pred), len(gt)), dtype=np.float32)
    if not pred or not gt:
        return cd, iou
    bp, bg = (_bboxes(pred), _bboxes(gt)) if boxes is None else boxes
    gap_r = np.maximum(np.maximum(bp[:, None, 0] - bg[None, :, 2], bg[None, :, 0] - bp[:, None, 2]), 0)
    gap_c = np.maximum(np.maximum(bp[:, None, 1] - bg[None, :, 3], bg[None, :, 1] - bp[:, None, 3]), 0)
    near_all = np.hypot(gap_r, gap_c) * resolution <= max_threshold + 1e-6
    js = np.flatnonzero(near_all.any(axis=0))
    if not len(js):
        return cd, iou
    sizes_p = np.array([len(p[0]) for p in pred])
    starts_p = np.concatenate(([0], np.cumsum(sizes_p)[:-1]))
    all_rows = np.concatenate([p[0] for p in pred])
    all_cols = np.concatenate([p[1] for p in pred])
    # the crop of each GT instance: its box and the boxes of the predictions near it
    big = np.iinfo(np.int64).max
    sub = near_all[:, js]
    r0 = np.minimum(bg[js, 0], np.where(sub, bp[:, :1], big).min(axis=0))
    c0 = np.minimum(bg[js, 1], np.where(sub, bp[:, 1:2], big).min(axis=0))
    r1 = np.maximum(bg[js, 2], np.where(sub, bp[:, 2:3], -1).max(axis=0)) + 1
    c1 = np.maximum(bg[js, 3], np.where(sub, bp[:, 3:4], -1).max(axis=0)) + 1
    widths = c1 - c0
    areas = (r1 - r0) * widths
    offsets = np.concatenate(([0], np.cumsum(areas)[:-1]))
    dists = np.empty(int(areas.sum()), np.float32)
    for k, j in enumerate(js):  # one exact distance transform per GT instance, into one flat buffer
        g = gt[j]
        src = np.ones((r1[k] - r0[k], widths[k]), np.uint8)
        src[g[0] - r0[k], g[1] - c0[k]] = 0
        dists[offsets[k] : offsets[k] + areas[k]] = cv2.distanceTransform(
            src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE
        ).reshape(-1)
    # every (pred, GT) pair near each other, and every pixel of the pair's prediction, gathered at once
    pair_i, pair_k = np.nonzero(sub)
    n_pix = sizes_p[pair_i]
    pair_start = np.concatenate(([0], np.cumsum(n_pix)[:-1]))
    pix = np.repeat(starts_p[pair_i], n_pix) + (np.arange(int(n_pix.sum())) - np.repeat(pair_start, n_pix))
    kk = np.repeat(pair_k, n_pix)
    flat = offsets[kk] + (all_rows[pix] - r0[kk]) * widths[kk] + (all_cols[pix] - c0[kk])
    d = dists[flat]
    mean = np.add.reduceat(d.astype(np.float64), pair_start) / n_pix
    pair_j = js[pair_k]
    cd[pair_i, pair_j] = mean.astype(np.float32) * np.float32(resolution)
    inter = np.add.reduceat((d == 0).astype(np.int64), pair_start)
    sizes_g = np.array([len(gt[j][0]) for j in pair_j])
    union = n_pix + sizes_g - inter
    iou[pair_i, pair_j] = inter.astype(np.float32) / (union + 1e-7).astype(np.float32)
    return cd, iou


def match(
    cd: np.ndarray, iou: np.ndarray, threshold: float, opts: PMapNetOptions
) -> tuple[list[tuple[int, int]], np.ndarray]:
    """P-MapNet's matching at ``threshold``: (pred, gt) matches in matching order, and which preds matched.

    Its loop takes the global arg-min of the CD matrix (first in row-major order on ties) until it is
    >= threshold, blanking (setting to the threshold) the row and column of every pair it takes. Blanking
    only removes entries, so that is the same as walking the pairs with CD < threshold in ascending (CD,
    row-major index) order and skipping those whose row or column was taken: what this does."""
    return _walk(_candidates(cd, iou, opts), cd, iou, threshold, opts)


def _candidates(cd: np.ndarray, iou: np.ndarray, opts: PMapNetOptions) -> np.ndarray:
    """Flat indices of the pairs that may be taken, in ascending (CD, row-major index) order."""
    flat_cd = cd.reshape(-1)
    cand = np.flatnonzero(np.isfinite(flat_cd))
    if not opts.blank_failed_gate:  # the fixed variant: a pair failing the gate is no candidate
        cand = cand[iou.reshape(-1)[cand] >= np.float32(opts.iou_gate)]
    return cand[np.lexsort((cand, flat_cd[cand]))]


def _walk(
    order: np.ndarray, cd: np.ndarray, iou: np.ndarray, threshold: float, opts: PMapNetOptions
) -> tuple[list[tuple[int, int]], np.ndarray]:
    thr = np.float32(threshold)
    gate = np.float32(opts.iou_gate)
    width = cd.shape[1]
    rows_taken: set[int] = set()
    cols_taken: set[int] = set()
    matches: list[tuple[int, int]] = []
    taken = np.zeros(cd.shape[0], dtype=bool)
    flat_cd, flat_iou = cd.reshape(-1), iou.reshape(-1)
    for flat in order[flat_cd[order] < thr].tolist():
        i, j = divmod(flat, width)
        if i in rows_taken or j in cols_taken:
            continue
        if flat_iou[flat] >= gate:
            matches.append((i, j))
            taken[i] = True
        rows_taken.add(i)
        cols_taken.add(j)
    return matches, taken


def frame_ap(
    cd: np.ndarray,
    iou: np.ndarray,
    confidence: np.ndarray,
    num_gt: int,
    thresholds: Sequence[float],
    opts: PMapNetOptions,
) -> np.ndarray:
    """(T,) float32 AP of one frame and class (steps 7-9)."""
    out = np.zeros(len(thresholds), dtype=np.float32)
    if num_gt == 0 or len(confidence) == 0 or not (cd < np.float32(max(thresholds))).any():
        return out  # no TP is possible: precision 0 (or no prediction) at every recall, AP 0
    candidates = _candidates(cd, iou, opts)
    for t, threshold in enumerate(thresholds):
        matches, taken = _walk(candidates, cd, iou, threshold, opts)
        if not matches:
            continue  # only FPs: AP 0
        matched = np.asarray([i for i, _ in matches], dtype=np.int64)
        conf_arr = np.concatenate((confidence[matched], confidence[~taken]))
        tp_flag = np.concatenate((np.ones(len(matched), np.int64), np.zeros(int((~taken).sum()), np.int64)))
        order = np.argsort(conf_arr if opts.ascending else -conf_arr, kind="stable")
        tp = np.cumsum(tp_flag[order])
        fp = np.arange(1, len(order) + 1) - tp
        # torch divides its int64 counts in float32
        precision = tp.astype(np.float32) / (tp + fp).astype(np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            recall = tp.astype(np.float32) / np.float32(num_gt)
        rec_order = np.argsort(recall, kind="stable")
        recall, precision, tp = recall[rec_order], precision[rec_order], tp[rec_order]
        precision = np.maximum.accumulate(precision[::-1])[::-1]
        if opts.float32_recalls:  # the first recall >= r (recall is sorted; NaN recalls sort last)
            first = np.searchsorted(recall, SAMPLED_RECALLS, side="left")
            first_ok = first < len(recall)
            first_ok[first_ok] &= recall[first[first_ok]] >= SAMPLED_RECALLS[first_ok]
        else:  # exactly recall >= k / 10, in whole numbers: tp * 10 >= k * num_gt
            need = np.arange(1, len(SAMPLED_RECALLS) + 1) * num_gt
            first = np.searchsorted(tp * 10, need, side="left")
            first_ok = (first < len(tp)) & (num_gt > 0)
        acc = np.float32(0.0)
        for k in np.flatnonzero(first_ok):  # float32 sum in order, as P-MapNet's loop adds them
            acc = np.float32(acc + precision[first[k]])
        out[t] = np.float32(acc / np.float32(len(SAMPLED_RECALLS)))
    return out


def evaluate_pmapnet(
    data: EvalInputs,
    range_m: tuple[float, float],
    resolution: float,
    thresholds: Sequence[float],
    opts: PMapNetOptions = FAITHFUL,
    progress: bool | None = False,
) -> tuple[dict[str, dict[str, float | None]], float | None, dict[str, dict[str, int]]]:
    """AP per class and threshold (None: a class with no instance in any frame), mAP (mean of the
    non-None APs) and instance counts, under P-MapNet's protocol variant ``opts``."""
    shape = canvas_shape(range_m, resolution)
    if opts.overwrite and (shape[0] > IOU_CANVAS[0] or shape[1] > IOU_CANVAS[1]):
        warnings.warn(
            f"a {shape[0]} x {shape[1]} px canvas exceeds P-MapNet's hard-coded {IOU_CANVAS[0]} x {IOU_CANVAS[1]} "
            "IoU canvas, where its code fails; the IoU is computed on the whole canvas",
            VectorEvalWarning,
            stacklevel=3,
        )
    hx, hy = 0.5 * range_m[0], 0.5 * range_m[1]
    box = (-hx, -hy, hx, hy)
    pred_parts, pred_cut = clip_parts(data.pred, box)
    gt_parts, _ = clip_parts(data.gt, box)
    if opts.gt_resample_m is not None:
        gt_parts = resample_step(gt_parts, opts.gt_resample_m)
    n_frames = len(data.sample_ids)
    sums = np.zeros((len(CLASSES), len(thresholds)), dtype=np.float32)
    count = np.zeros((len(CLASSES), len(thresholds)), dtype=np.float32)
    inst_counts = np.zeros((len(CLASSES), 2), dtype=np.int64)
    max_thr = float(max(thresholds))
    # rows of each frame, class by class then in file order (P-MapNet's drawing order)
    p_order = np.lexsort((pred_parts.row, pred_parts.label, pred_parts.frame))
    g_order = np.lexsort((gt_parts.row, gt_parts.label, gt_parts.frame))
    cut_rows = np.flatnonzero(pred_cut)
    cut_order = cut_rows[np.lexsort((data.pred.row[cut_rows], data.pred.label[cut_rows], data.pred.frame[cut_rows]))]
    p_bounds = np.searchsorted(pred_parts.frame[p_order], np.arange(n_frames + 1))
    g_bounds = np.searchsorted(gt_parts.frame[g_order], np.arange(n_frames + 1))
    c_bounds = np.searchsorted(data.pred.frame[cut_order], np.arange(n_frames + 1))
    from tqdm import tqdm

    frames = tqdm(range(n_frames), desc=opts.name, unit=" samples", disable=None if progress is None else not progress)
    pred_pix = _pixel_coords(pred_parts.coords, range_m, shape)
    gt_pix = _pixel_coords(gt_parts.coords, range_m, shape)
    no_rows, no_scores = np.zeros(0, np.int64), np.zeros(0)
    for f in frames:
        rows_f = cut_order[c_bounds[f] : c_bounds[f + 1]]
        pred_inst = _draw_frame(
            pred_pix,
            pred_parts,
            p_order[p_bounds[f] : p_bounds[f + 1]],
            data.pred.row[rows_f],
            data.pred.score[rows_f],
            shape,
            opts,
        )
        gt_inst = _draw_frame(gt_pix, gt_parts, g_order[g_bounds[f] : g_bounds[f + 1]], no_rows, no_scores, shape, opts)
        for c in range(len(CLASSES)):
            pi, gi = pred_inst[c], gt_inst[c]
            if not pi.pixels and not gi.pixels:
                continue
            inst_counts[c] += (len(pi.pixels), len(gi.pixels))
            cd, iou = pair_matrices(pi.pixels, gi.pixels, resolution, max_thr, (pi.boxes, gi.boxes))
            sums[c] += frame_ap(cd, iou, pi.confidence, len(gi.pixels), thresholds, opts)
            count[c] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        ap_table = sums / count
    ap: dict[str, dict[str, float | None]] = {}
    for c, name in enumerate(CLASSES):
        ap[name] = {
            f"{float(t)}": (None if np.isnan(ap_table[c, k]) else float(ap_table[c, k]))
            for k, t in enumerate(thresholds)
        }
    finite = ap_table[~np.isnan(ap_table)]
    mean = float(finite.astype(np.float64).mean()) if finite.size else None
    counts = {name: {"pred": int(inst_counts[c, 0]), "gt": int(inst_counts[c, 1])} for c, name in enumerate(CLASSES)}
    return ap, mean, counts
