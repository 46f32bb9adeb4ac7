"""P-MapNet's vector AP, step by step as its code does it (P-MapNet ``b8b4cf2``: ``rasterize.py`` =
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

What our code cannot reproduce digit for digit, and why: distances are exact Euclidean pixel distances
(the correctly rounded float32 of each, :mod:`.pmapnet_chamfer`) where ``torch.cdist`` uses a float32 matrix-product form
above 25 points whose rounding (~1e-2 m at 60 m coordinates) depends on the GPU's BLAS; a line cut into
a collection of lines and points (touching a patch corner) has its lines drawn, where P-MapNet's code
fails.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...classes import CLASSES
from ...errors import ConfigError
from .inputs import EvalInputs, Lines, VectorEvalWarning, clip_parts, interpolate
from .pmapnet_chamfer import Pairs, pair_distances
from .pmapnet_raster import InstanceTable, draw_overwriting, draw_separately, make_table, part_boxes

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
    counts = counts[keep].astype(np.int64)
    return Lines(
        pts[keep[owner]].astype(np.float64),
        np.cumsum(counts) - counts,
        counts,
        lines.frame[keep].astype(np.int64),
        lines.label[keep].astype(np.int64),
        lines.score[keep].astype(np.float64),
        lines.row[keep].astype(np.int64),
    )


def _pixel_coords(points: np.ndarray, range_m: tuple[float, float], shape: tuple[int, int]) -> np.ndarray:
    """P-MapNet's pixel maths: translate then scale (shapely's affine), then int32 truncation."""
    h, w = shape
    col = (points[:, 0] + range_m[0] / 2.0) * (w / range_m[0])
    row = (points[:, 1] + range_m[1] / 2.0) * (h / range_m[1])
    return np.column_stack((col, row)).astype(np.int32)


def match(
    cd: np.ndarray, iou: np.ndarray, threshold: float, opts: PMapNetOptions
) -> tuple[list[tuple[int, int]], np.ndarray]:
    """P-MapNet's matching at ``threshold`` on (P, G) CD and IoU matrices: (pred, gt) matches in matching
    order, and which preds matched.

    Its loop takes the global arg-min of the CD matrix (first in row-major order on ties) until it is
    >= threshold, blanking (setting to the threshold) the row and column of every pair it takes. Blanking
    only removes entries, so that is the same as walking the pairs with CD < threshold in ascending (CD,
    row-major index) order and skipping those whose row or column was taken: what :func:`walk` does (the
    evaluation walks every frame's and class's pairs of a chunk of frames at once)."""
    width = cd.shape[1]
    flat = np.flatnonzero(np.isfinite(cd.reshape(-1)))
    pi, pj = flat // width, flat % width
    cd_c, iou_c = cd.reshape(-1)[flat], iou.reshape(-1)[flat]
    order = _candidates(np.zeros(len(flat), np.int64), cd_c, iou_c, opts)
    taken_pos = walk(pi[order], pj[order], cd_c[order], iou_c[order], threshold, opts.iou_gate)
    matches = [(int(pi[order[k]]), int(pj[order[k]])) for k in taken_pos]
    taken = np.zeros(cd.shape[0], dtype=bool)
    taken[[i for i, _ in matches]] = True
    return matches, taken


def _candidates(group: np.ndarray, cd: np.ndarray, iou: np.ndarray, opts: PMapNetOptions) -> np.ndarray:
    """Indices of the pairs (given in group, then row-major order) that may be taken, in ascending (group,
    CD, row-major) order."""
    cand = np.arange(len(cd))
    if not opts.blank_failed_gate:  # the fixed variant: a pair failing the gate is no candidate
        cand = cand[iou >= np.float32(opts.iou_gate)]
    return cand[np.lexsort((cd[cand], group[cand]))]  # stable: row-major order on ties


def walk(i: np.ndarray, j: np.ndarray, cd: np.ndarray, iou: np.ndarray, threshold: float, gate: float) -> list[int]:
    """The positions of the matched pairs among candidates (pred ``i``, GT ``j``) given in walking order: a
    pair with CD < threshold whose pred and GT are both free is taken (its pred and GT are no longer free)
    and is a match when its IoU passes the gate. Pred and GT indices are unique across groups."""
    below = np.flatnonzero(cd < np.float32(threshold))
    passes = (iou[below] >= np.float32(gate)).tolist()
    rows_taken: set[int] = set()
    cols_taken: set[int] = set()
    matched: list[int] = []
    # a plain loop: greedy and sequential, over the few pairs below the threshold
    for k, a, b, ok in zip(below.tolist(), i[below].tolist(), j[below].tolist(), passes):
        if a in rows_taken or b in cols_taken:
            continue
        if ok:
            matched.append(k)
        rows_taken.add(a)
        cols_taken.add(b)
    return matched


def chunk_ap(
    pred: InstanceTable,
    num_gt: np.ndarray,
    pairs: Pairs,
    thresholds: Sequence[float],
    opts: PMapNetOptions,
) -> np.ndarray:
    """(groups, T) float32 AP of each (frame, class) group of a chunk (steps 7-9); 0 where no TP exists.

    Per threshold, the groups with a match each give one PR list: matches in matching order, then the
    unmatched predictions by id, sorted stably by confidence; all groups' lists are computed at once."""
    n_groups = len(num_gt)
    out = np.zeros((n_groups, len(thresholds)), dtype=np.float32)
    if not len(pairs):
        return out
    order = _candidates(pred.group[pairs.i], pairs.cd, pairs.iou, opts)
    ci, cj, ccd, ciou = pairs.i[order], pairs.j[order], pairs.cd[order], pairs.iou[order]
    for t, threshold in enumerate(thresholds):
        matched = ci[walk(ci, cj, ccd, ciou, threshold, opts.iou_gate)]
        if not len(matched):
            continue  # only FPs: AP 0
        taken = np.zeros(len(pred), dtype=bool)
        taken[matched] = True
        unmatched = np.flatnonzero(np.isin(pred.group, pred.group[matched]) & ~taken)
        entry = np.concatenate((matched, unmatched))
        is_tp = np.concatenate((np.ones(len(matched), np.int64), np.zeros(len(unmatched), np.int64)))
        rank = np.concatenate((np.arange(len(matched)), unmatched))
        conf = pred.confidence[entry]
        group = pred.group[entry]
        # by group, then confidence (stable: list order, matches first, on ties)
        perm = np.lexsort((rank, 1 - is_tp, conf if opts.ascending else -conf, group))
        out[:, t] = _pr_ap(group[perm], is_tp[perm], num_gt, n_groups, opts)
    return out


def _pr_ap(group: np.ndarray, is_tp: np.ndarray, num_gt: np.ndarray, n_groups: int, opts: PMapNetOptions) -> np.ndarray:
    """(n_groups,) float32 AP of the PR lists of ``group`` (sorted by group, each list in confidence order)."""
    seg_groups, seg_start, seg_len = np.unique(group, return_index=True, return_counts=True)
    seg = np.repeat(np.arange(len(seg_groups)), seg_len)
    cum = np.cumsum(is_tp)
    tp = cum - np.repeat(cum[seg_start] - is_tp[seg_start], seg_len)
    count = np.arange(len(group)) - np.repeat(seg_start, seg_len) + 1
    # torch divides its int64 counts in float32
    precision = tp.astype(np.float32) / count.astype(np.float32)
    gts = num_gt[group]
    recall = tp.astype(np.float32) / gts.astype(np.float32)
    # recall is non-decreasing along a list (P-MapNet's stable sort by recall keeps the order); the precision
    # envelope from the right, per list (an offset per list keeps the running maximum inside it)
    lift = 2.0 * (len(seg_groups) - seg)
    envelope = (np.maximum.accumulate((precision + lift)[::-1])[::-1] - lift).astype(np.float32)
    if opts.float32_recalls:  # the first recall >= r
        before = np.add.reduceat((recall[:, None] < SAMPLED_RECALLS[None, :]).astype(np.int64), seg_start, axis=0)
    else:  # exactly recall >= k / 10, in whole numbers: tp * 10 >= k * num_gt
        need = np.arange(1, len(SAMPLED_RECALLS) + 1)[None, :] * gts[:, None]
        before = np.add.reduceat((tp[:, None] * 10 < need).astype(np.int64), seg_start, axis=0)
    found = before < seg_len[:, None]
    at = np.minimum(seg_start[:, None] + before, len(group) - 1)
    values = np.where(found, envelope[at], np.float32(0.0))
    acc = np.zeros(len(seg_groups), np.float32)
    for k in range(len(SAMPLED_RECALLS)):  # float32 sum in order, as P-MapNet's loop adds them
        acc = acc + values[:, k]
    ap = np.zeros(n_groups, np.float32)
    ap[seg_groups] = acc / np.float32(len(SAMPLED_RECALLS))
    return ap


#: frames drawn and scored together (16: ~20 % faster than 32 at ~30 elements per sample, its arrays smaller)
CHUNK_FRAMES = 16


def evaluate_pmapnet(
    data: EvalInputs,
    range_m: tuple[float, float],
    resolution: float,
    thresholds: Sequence[float],
    opts: PMapNetOptions = FAITHFUL,
    progress: bool | None = False,
    workers: int = 1,
) -> tuple[dict[str, dict[str, float | None]], float | None, dict[str, dict[str, int]]]:
    """AP per class and threshold (None: a class with no instance in any frame), mAP (mean of the
    non-None APs) and instance counts, under P-MapNet's protocol variant ``opts``; ``workers``: chunks
    of frames scored in that many processes (:mod:`.parallel`; the same result)."""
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
    n_cls = len(CLASSES)
    sums = np.zeros((n_cls, len(thresholds)), dtype=np.float32)
    count = np.zeros((n_cls, len(thresholds)), dtype=np.float32)
    inst_counts = np.zeros((n_cls, 2), dtype=np.int64)
    max_thr = float(max(thresholds))
    # rows of each frame, class by class then in file order (P-MapNet's drawing order)
    p_order = np.lexsort((pred_parts.row, pred_parts.label, pred_parts.frame))
    g_order = np.lexsort((gt_parts.row, gt_parts.label, gt_parts.frame))
    cut_rows = np.flatnonzero(pred_cut)
    cut_order = cut_rows[np.lexsort((data.pred.row[cut_rows], data.pred.label[cut_rows], data.pred.frame[cut_rows]))]
    p_bounds = np.searchsorted(pred_parts.frame[p_order], np.arange(n_frames + 1))
    g_bounds = np.searchsorted(gt_parts.frame[g_order], np.arange(n_frames + 1))
    c_bounds = np.searchsorted(data.pred.frame[cut_order], np.arange(n_frames + 1))
    pred_pix = _pixel_coords(pred_parts.coords, range_m, shape)
    gt_pix = _pixel_coords(gt_parts.coords, range_m, shape)
    pred_boxes, gt_boxes = part_boxes(pred_pix, pred_parts), part_boxes(gt_pix, gt_parts)
    from tqdm import tqdm

    from .parallel import map_pieces

    chunk = _Chunk(
        pred_pix, pred_parts, pred_boxes, p_order, p_bounds, gt_pix, gt_parts, gt_boxes, g_order, g_bounds,
        cut_order, c_bounds, data.pred, n_frames, shape, resolution, max_thr, tuple(thresholds), opts,
    )  # fmt: skip
    bar = tqdm(total=n_frames, desc=opts.name, unit=" samples", disable=None if progress is None else not progress)
    starts = list(range(0, n_frames, CHUNK_FRAMES))
    for ap, num_pred, num_gt, scored in map_pieces(_score_chunk, (chunk,), starts, workers):
        inst_counts[:, 0] += num_pred
        inst_counts[:, 1] += num_gt
        count += scored[:, None].astype(np.float32)
        # float32 sums frame by frame, in frame order (a frame not scored adds an exact 0)
        sums = np.cumsum(np.concatenate((sums[None], ap), axis=0), axis=0, dtype=np.float32)[-1]
        bar.update(len(ap))
    bar.close()
    with np.errstate(invalid="ignore", divide="ignore"):
        ap_table = sums / count
    ap_out: dict[str, dict[str, float | None]] = {}
    for c, name in enumerate(CLASSES):
        ap_out[name] = {
            f"{float(t)}": (None if np.isnan(ap_table[c, k]) else float(ap_table[c, k]))
            for k, t in enumerate(thresholds)
        }
    finite = ap_table[~np.isnan(ap_table)]
    mean = float(finite.astype(np.float64).mean()) if finite.size else None
    counts = {name: {"pred": int(inst_counts[c, 0]), "gt": int(inst_counts[c, 1])} for c, name in enumerate(CLASSES)}
    return ap_out, mean, counts


@dataclass(frozen=True)
class _Chunk:
    """What scoring a chunk of frames reads (:func:`_score_chunk`): both sides' parts in pixels with their
    boxes, drawing order and frame bounds, PRED's cut rows, the canvas and the protocol."""

    pred_pix: np.ndarray
    pred_parts: Lines
    pred_boxes: np.ndarray
    p_order: np.ndarray
    p_bounds: np.ndarray
    gt_pix: np.ndarray
    gt_parts: Lines
    gt_boxes: np.ndarray
    g_order: np.ndarray
    g_bounds: np.ndarray
    cut_order: np.ndarray
    c_bounds: np.ndarray
    pred_rows: Lines
    n_frames: int
    shape: tuple[int, int]
    resolution: float
    max_threshold: float
    thresholds: tuple[float, ...]
    opts: PMapNetOptions


def _score_chunk(c: _Chunk, f0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The frames ``f0 .. f0 + CHUNK_FRAMES - 1``: AP per frame, class and threshold (float32), and per
    class the predicted and GT instances and the frames scored (those where either side has one)."""
    f1 = min(f0 + CHUNK_FRAMES, c.n_frames)
    n_cls = len(CLASSES)
    p_idx = c.p_order[c.p_bounds[f0] : c.p_bounds[f1]]
    g_idx = c.g_order[c.g_bounds[f0] : c.g_bounds[f1]]
    cut = c.cut_order[c.c_bounds[f0] : c.c_bounds[f1]]
    pred_t = _draw(c.pred_pix, c.pred_parts, c.pred_boxes, p_idx, f0, f1, c.shape, c.opts, c.pred_rows, cut, c.c_bounds)
    gt_t = _draw(c.gt_pix, c.gt_parts, c.gt_boxes, g_idx, f0, f1, c.shape, c.opts, None, cut[:0], c.c_bounds)
    n_groups = (f1 - f0) * n_cls
    num_pred = np.bincount(pred_t.group, minlength=n_groups).reshape(-1, n_cls)
    num_gt = np.bincount(gt_t.group, minlength=n_groups)
    pairs = pair_distances(pred_t, gt_t, n_groups, c.resolution, c.max_threshold, c.shape)
    ap = chunk_ap(pred_t, num_gt, pairs, c.thresholds, c.opts).reshape(f1 - f0, n_cls, len(c.thresholds))
    num_gt = num_gt.reshape(-1, n_cls)
    scored = (num_pred > 0) | (num_gt > 0)  # a frame and class with neither is skipped
    return ap, num_pred.sum(axis=0), num_gt.sum(axis=0), scored.sum(axis=0)


def _draw(
    pix: np.ndarray,
    parts: Lines,
    boxes: np.ndarray,
    idx: np.ndarray,
    f0: int,
    f1: int,
    shape: tuple[int, int],
    opts: PMapNetOptions,
    rows: Lines | None,
    cut: np.ndarray,
    c_bounds: np.ndarray,
) -> InstanceTable:
    """The instances of frames ``f0 .. f1 - 1``: their parts ``idx`` drawn (steps 3-5), frame by frame and
    class by class. ``rows``: the PRED rows (None for GT) and ``cut`` those of the frames whose cut is not
    empty (by frame, class, row; ``c_bounds``: where each frame's begin): P-MapNet appends one confidence
    per such row."""
    n_cls, n_frames = len(CLASSES), f1 - f0
    frame = parts.frame[idx] - f0
    if opts.overwrite:
        per_frame = np.diff(c_bounds[f0 : f1 + 1]) if rows is not None else np.zeros(n_frames, np.int64)
        conf_len = np.maximum(opts.max_line_count, per_frame + 1)
        line_conf = np.full((n_frames, int(conf_len.max(initial=1))), -1.0, np.float32)
        if rows is not None and len(cut):
            at = np.arange(len(cut)) - np.repeat(np.cumsum(per_frame) - per_frame, per_frame) + 1
            line_conf[np.repeat(np.arange(n_frames), per_frame), at] = rows.score[cut]
        group, sizes, conf, pixels = draw_overwriting(
            pix,
            parts,
            boxes,
            idx,
            frame,
            n_frames,
            n_cls,
            line_conf,
            conf_len,
            shape,
            opts.thickness_px,
            opts.uint8_ids,
        )
        return make_table(group, sizes, conf, pixels, shape[1], np.float32)
    # every part comes from a row with a non-empty cut, whose score is the part's confidence
    conf_of_part = rows.score[parts.row[idx]] if rows is not None else np.full(len(idx), -1.0)
    group, sizes, conf, pixels = draw_separately(
        pix, parts, boxes, idx, frame, n_cls, conf_of_part, shape, opts.thickness_px
    )
    return make_table(group, sizes, conf, pixels, shape[1], np.float64)
