"""MapTR's vector AP, step by step as its code does it (MapTR ``a6872d8``; ``mu/`` =
``projects/mmdet3d_plugin/datasets/map_utils/``, ``nmd`` = ``.../datasets/nuscenes_map_dataset.py``).

1. Patch ``range_m = (X, Y)`` centred on the ego (nmd:929-932: 60 x 30 m). Ego (x fwd, y left) versus
   MapTR's LiDAR frame (x right, y fwd) is a rotation: distances, hence AP, are unchanged.
2. GT: every GT row (a map line) cut to the patch, one instance per part (nmd:837, 616-628).
   PRED: as given, never clipped (nmd:1289-1303).
3. Every line, PRED and GT, resampled to :data:`NUM_POINTS` = 100 points evenly spaced along it, end
   points kept (``np.linspace(0, L, 100)`` + ``interpolate``, mu/mean_ap.py:96-98, 122-124).
4. Pre-filter: a pair is scored only when its two 100-point lines, each buffered by :data:`BUFFER_M`
   = 2 m with flat caps and mitre joins, intersect (mu/tpfp_chamfer.py:25-49); other pairs score -100.
5. Score = -(mean pred->gt nearest distance + mean gt->pred nearest distance) / 2 (tpfp_chamfer:53-59).
6. Per frame and class, per threshold: predictions by descending score (tpfp.py:65); each takes its best
   GT (arg-max score, first on ties); TP iff that score >= -threshold (inclusive) and that GT is still
   uncovered, else FP; no fallback to a second-best GT (tpfp.py:61-79). A frame without GT: all FP.
7. Per class over the whole dataset: every prediction ranked by ``np.argsort(-score)``, cumulative TP/FP
   (float32), recall = TP / max(num_gt, eps), precision = TP / max(TP + FP, eps), AP = VOC area under the
   precision envelope (mu/mean_ap.py:14-58, 283-301), stored as float32.
8. Thresholds 0.5 / 1.0 / 1.5 m; mAP = mean over the 3 classes and 3 thresholds, a class without GT
   counting with AP 0 (nmd:1397-1421).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from ...classes import CLASSES
from .inputs import EvalInputs, Lines, clip_parts, interpolate

#: points every line is resampled to (``num_fixed_sample_pts``, mu/mean_ap.py:147)
NUM_POINTS = 100
#: buffer of the pre-filter, metres (``linewidth=2.``, mu/tpfp.py:59)
BUFFER_M = 2.0
#: score of a pair that fails the pre-filter (tpfp_chamfer.py:40)
NO_OVERLAP = -100.0
#: pairs whose Chamfer distance is computed at once (chunk x 100 x 100 float64: 16 keeps it in cache)
_CHUNK = 16


def resample_fixed(lines: Lines, n: int = NUM_POINTS) -> np.ndarray:
    """(L, n, 2): each line at ``np.linspace(0, length, n)`` (MapTR's resampling)."""
    if not len(lines):
        return np.zeros((0, n, 2))
    lengths = lines.lengths()
    distances = np.linspace(0.0, lengths, n, axis=-1)  # row k: np.linspace(0, L_k, n), bit for bit
    out = np.empty((len(lines), n, 2))
    # a line of one segment (most dividers): interpolate's own arithmetic for it, without its segment search
    one = lines.counts == 2
    if one.any():
        p0 = lines.coords[lines.starts[one]]
        step = lines.coords[lines.starts[one] + 1] - p0
        seg = np.hypot(step[:, 0], step[:, 1])[:, None]
        frac = np.where(seg > 0, distances[one] / np.where(seg > 0, seg, 1.0), 0.0)
        out[one] = p0[:, None, :] + np.clip(frac, 0.0, 1.0)[..., None] * step[:, None, :]
    rest = np.flatnonzero(~one)
    if len(rest):
        owner = np.repeat(rest, n)
        out[rest] = interpolate(lines, distances[rest].reshape(-1), owner).reshape(len(rest), n, 2)
    return out


def _pairs(pred_frame: np.ndarray, gt_frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (pred, gt) index pair of the same frame."""
    order_p, order_g = np.argsort(pred_frame, kind="stable"), np.argsort(gt_frame, kind="stable")
    frames = np.union1d(pred_frame, gt_frame)
    cp = np.searchsorted(pred_frame[order_p], frames, side="right") - np.searchsorted(pred_frame[order_p], frames)
    cg = np.searchsorted(gt_frame[order_g], frames, side="right") - np.searchsorted(gt_frame[order_g], frames)
    sp = np.searchsorted(pred_frame[order_p], frames)
    sg = np.searchsorted(gt_frame[order_g], frames)
    n = cp * cg
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    which = np.repeat(np.arange(len(frames)), n)
    local = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    i = sp[which] + local // cg[which]
    j = sg[which] + local % cg[which]
    return order_p[i], order_g[j]


def chamfer_pairs(
    pred_pts: np.ndarray, gt_pts: np.ndarray, pi: np.ndarray, gj: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(mean pred->gt + mean gt->pred) / 2 nearest-point distances of the pairs, metres, as scipy's cdist
    gives them (the square root of the summed squared differences; the root is taken of the minima only,
    the same since it is monotonic); and for each pred point the index of its nearest GT point (P, 100)."""
    out = np.empty(len(pi))
    n, m = pred_pts.shape[1], gt_pts.shape[1]
    nearest = np.empty((len(pi), n), dtype=np.int64)
    # x and y planes apart, and two reused buffers: the squared distances in place, no temporaries
    px, py = np.ascontiguousarray(pred_pts[..., 0]), np.ascontiguousarray(pred_pts[..., 1])
    gx, gy = np.ascontiguousarray(gt_pts[..., 0]), np.ascontiguousarray(gt_pts[..., 1])
    buf, tmp = np.empty((_CHUNK, n, m)), np.empty((_CHUNK, n, m))
    for s in range(0, len(pi), _CHUNK):
        a, b = pi[s : s + _CHUNK], gj[s : s + _CHUNK]
        d2, dy = buf[: len(a)], tmp[: len(a)]
        np.subtract(px[a][:, :, None], gx[b][:, None, :], out=d2)
        np.multiply(d2, d2, out=d2)
        np.subtract(py[a][:, :, None], gy[b][:, None, :], out=dy)
        np.multiply(dy, dy, out=dy)
        d2 += dy
        k = d2.argmin(axis=2)
        nearest[s : s + _CHUNK] = k
        ab = np.sqrt(np.take_along_axis(d2, k[:, :, None], axis=2)[:, :, 0]).mean(axis=1)
        out[s : s + _CHUNK] = (ab + np.sqrt(d2.min(axis=1)).mean(axis=1)) / 2
    return out, nearest


def _bbox_bound(x: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mean distance of each line's points (x, y: (P, n)) to the other line's bounding box (lo, hi: (P, 2)): a
    lower bound of the mean nearest-point distance (every point of the other line is inside its box)."""
    dx = np.maximum(np.maximum(lo[:, :1] - x, x - hi[:, :1]), 0.0)
    dy = np.maximum(np.maximum(lo[:, 1:] - y, y - hi[:, 1:]), 0.0)
    return np.hypot(dx, dy).mean(axis=1)


def _surely_meet(pred_pts: np.ndarray, gt_pts: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    """(P,) True where some pred point lies inside the 2 m rectangle of a segment of the GT line next to its
    nearest GT point: that point is in both buffers (its own line's, and the GT segment's flat-capped
    rectangle), so the buffers meet. False means "not shown" (the buffers are then intersected)."""
    n = gt_pts.shape[1]
    hit = np.zeros(len(pred_pts), dtype=bool)
    todo = np.arange(len(pred_pts))
    for shift in (0, -1):  # the segment after the nearest point, then (where not shown yet) the one before
        k = np.clip(nearest[todo] + shift, 0, n - 2)
        rows = todo[:, None]
        p0, p1 = gt_pts[rows, k], gt_pts[rows, k + 1]
        seg = p1 - p0
        length2 = (seg**2).sum(axis=-1)
        rel = pred_pts[todo] - p0
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (rel * seg).sum(axis=-1) / length2
            perp = np.abs(rel[..., 0] * seg[..., 1] - rel[..., 1] * seg[..., 0]) / np.sqrt(length2)
        # margins keep the test on the safe side of GEOS' rounding of the buffer outline
        inside = (length2 > 1e-12) & (t > 1e-9) & (t < 1 - 1e-9) & (perp < BUFFER_M - 1e-6)
        hit[todo] = inside.any(axis=1)
        todo = todo[~hit[todo]]
    return hit


def _buffers(points: np.ndarray) -> np.ndarray:
    lines = shapely.linestrings(points.reshape(-1, 2), indices=np.repeat(np.arange(len(points)), points.shape[1]))
    buffers = shapely.buffer(lines, BUFFER_M, cap_style="flat", join_style="mitre")
    shapely.prepare(buffers)
    return np.asarray(buffers, dtype=object)


def _lazy_chamfer(
    pts_p: np.ndarray,
    pts_g: np.ndarray,
    pi: np.ndarray,
    gj: np.ndarray,
    bound: np.ndarray,
    pred_len: np.ndarray,
    max_threshold: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Chamfer distances of the pairs (pi, gj) with lower bounds ``bound``, where they can matter: first each
    prediction's pair of the smallest bound; where that one's distance is within ``max_threshold`` and the
    cheap test shows its buffers meet, it beats every pair whose bound exceeds its distance (by far more than
    rounding), whose distance is left +inf. Returns the distances, nearest GT points (as
    :func:`chamfer_pairs`), and which pairs had the cheap test and what it showed."""
    cd = np.full(len(pi), np.inf)
    nearest = np.zeros((len(pi), pts_p.shape[1]), dtype=np.int64)
    order = np.lexsort((gj, bound, pi))
    head = order[np.concatenate(([True], pi[order][1:] != pi[order][:-1]))]
    cd[head], nearest[head] = chamfer_pairs(pts_p, pts_g, pi[head], gj[head])
    tested = np.zeros(len(pi), dtype=bool)
    shown = np.zeros(len(pi), dtype=bool)
    near = head[cd[head] <= max_threshold]
    tested[near] = True
    shown[near] = _surely_meet(pts_p[pi[near]], pts_g[gj[near]], nearest[near]) & (pred_len[pi[near]] > 1e-9)
    limit = np.full(len(pred_len), np.inf)
    limit[pi[shown]] = cd[shown]
    rest = np.flatnonzero(bound <= limit[pi] + 1e-9)
    rest = rest[~np.isin(rest, head)]
    cd[rest], nearest[rest] = chamfer_pairs(pts_p, pts_g, pi[rest], gj[rest])
    return cd, nearest, tested, shown


def best_gt(pred: Lines, gt: Lines, max_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per prediction: the score of its best GT of the same frame and that GT's index, where they can
    matter (steps 4-6): exact for a prediction whose best score is >= -``max_threshold``; otherwise
    NO_OVERLAP and -1 (such a prediction is FP at every threshold, whichever GT is its best).

    Best = arg-max score, the first GT (in GT order) on ties, as ``np.argmax`` gives it. The buffers and
    Chamfer distances are computed only where they can change that (same results, less work): a pair
    whose boxes of 100 points lie farther apart than ``max_threshold`` has a Chamfer distance above it,
    and a pair with a Chamfer distance above it cannot make a TP whether its buffers meet or not; nor can a
    pair whose lower bound exceeds the distance of a pair of the same prediction whose buffers meet
    (:func:`_lazy_chamfer`)."""
    n = len(pred)
    best = np.full(n, NO_OVERLAP)
    arg = np.full(n, -1, dtype=np.int64)
    if not n or not len(gt):
        return best, arg
    pts_p, pts_g = resample_fixed(pred), resample_fixed(gt)
    pi, gj = _pairs(pred.frame, gt.frame)
    if not len(pi):
        return best, arg
    lo_p, hi_p = pts_p.min(axis=1), pts_p.max(axis=1)
    lo_g, hi_g = pts_g.min(axis=1), pts_g.max(axis=1)
    gap = np.maximum(np.maximum(lo_p[pi] - hi_g[gj], lo_g[gj] - hi_p[pi]), 0.0)
    near = np.hypot(gap[:, 0], gap[:, 1]) <= max_threshold
    pi, gj = pi[near], gj[near]
    # the bound is the mean of two non-negative halves: one above twice the threshold settles the pair alone
    # x and y planes apart (contiguous rows for the bound's element-wise steps)
    xp, yp = np.ascontiguousarray(pts_p[..., 0]), np.ascontiguousarray(pts_p[..., 1])
    xg, yg = np.ascontiguousarray(pts_g[..., 0]), np.ascontiguousarray(pts_g[..., 1])
    half = _bbox_bound(xp[pi], yp[pi], lo_g[gj], hi_g[gj])
    keep = half <= 2 * max_threshold
    pi, gj, half = pi[keep], gj[keep], half[keep]
    bound = (half + _bbox_bound(xg[gj], yg[gj], lo_p[pi], hi_p[pi])) / 2
    keep = bound <= max_threshold
    pi, gj, bound = pi[keep], gj[keep], bound[keep]
    if not len(pi):
        return best, arg
    # the test needs each pred point inside its own buffer: not so for a zero-length line (empty buffer)
    pred_len = np.hypot(*np.diff(pts_p, axis=1).transpose(2, 0, 1)).sum(axis=1)
    cd, nearest, tested, shown = _lazy_chamfer(pts_p, pts_g, pi, gj, bound, pred_len, max_threshold)
    close = cd <= max_threshold
    pi, gj, cd, nearest, tested, shown = pi[close], gj[close], cd[close], nearest[close], tested[close], shown[close]
    if not len(pi):
        return best, arg
    # candidates of each prediction by descending score (lowest GT index on ties): its best is the first
    # whose buffers meet, so the buffers are intersected only where the cheap test cannot show it
    order = np.lexsort((gj, cd, pi))
    pi, gj, cd, nearest, tested, shown = pi[order], gj[order], cd[order], nearest[order], tested[order], shown[order]
    first = np.ones(len(pi), dtype=bool)
    first[1:] = pi[1:] != pi[:-1]
    # the cheap test on each prediction's first candidate; where it shows nothing, on the other candidates
    # (on each pair at most once: some were tested when their distances were computed)
    meets = shown.copy()
    lead = np.flatnonzero(first & ~tested)
    meets[lead] = _surely_meet(pts_p[pi[lead]], pts_g[gj[lead]], nearest[lead]) & (pred_len[pi[lead]] > 1e-9)
    settled = np.zeros(n, dtype=bool)
    settled[pi[first & meets]] = True  # its first candidate is its best: the later ones cannot change that
    later = np.flatnonzero(~first & ~tested & ~settled[pi])
    meets[later] = _surely_meet(pts_p[pi[later]], pts_g[gj[later]], nearest[later]) & (pred_len[pi[later]] > 1e-9)
    unknown = np.flatnonzero(~meets & ~settled[pi])
    if len(unknown):
        buf_p = _buffers(pts_p[pi[unknown]])
        buf_g = _buffers(pts_g[gj[unknown]])
        meets[unknown] = shapely.intersects(buf_p, buf_g)
    pi, gj, score = pi[meets], gj[meets], -cd[meets]
    if not len(pi):
        return best, arg
    # per prediction the highest score, the lowest GT index among equal ones; GT indices of a frame
    # are in GT order, so the lowest index is np.argmax's first
    order = np.lexsort((gj, -score, pi))
    first = np.ones(len(order), dtype=bool)
    first[1:] = pi[order][1:] != pi[order][:-1]
    chosen = order[first]
    best[pi[chosen]] = score[chosen]
    arg[pi[chosen]] = gj[chosen]
    return best, arg


def tp_flags(pred: Lines, best: np.ndarray, arg: np.ndarray, threshold: float) -> np.ndarray:
    """(L,) float32 1/0: TP of each prediction at ``threshold`` (step 6), in prediction order."""
    tp = np.zeros(len(pred), dtype=np.float32)
    if not len(pred):
        return tp
    # the order MapTR visits a frame's predictions in: np.argsort(-scores) of that frame's (class's) rows
    visit = np.empty(len(pred), dtype=np.int64)
    order = np.argsort(pred.frame, kind="stable")
    frames, starts = np.unique(pred.frame[order], return_index=True)
    bounds = np.append(starts, len(order))
    for k in range(len(frames)):
        rows = order[bounds[k] : bounds[k + 1]]
        visit[bounds[k] : bounds[k + 1]] = rows[np.argsort(-pred.score[rows])]
    ok = (best[visit] >= -threshold) & (arg[visit] >= 0)
    cand = visit[ok]
    # the first qualifying prediction of each GT (in visiting order) covers it; the others are FP
    _, first = np.unique(arg[cand], return_index=True)
    tp[cand[first]] = 1.0
    return tp


def voc_area_ap(scores: np.ndarray, tp: np.ndarray, num_gts: int) -> float:
    """MapTR's ``eval_map`` + ``average_precision(mode='area')`` for one class and threshold."""
    sort = np.argsort(-scores)
    tp_s = np.cumsum(tp[sort], dtype=np.float32)
    fp_s = np.cumsum((1.0 - tp[sort]).astype(np.float32), dtype=np.float32)
    eps = np.finfo(np.float32).eps
    recalls = tp_s / np.maximum(np.float64(num_gts), eps)
    precisions = tp_s / np.maximum(tp_s + fp_s, eps)
    mrec = np.concatenate(([0.0], recalls, [1.0]))
    mpre = np.concatenate(([0.0], precisions.astype(np.float64), [0.0]))
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    ind = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.float32(np.sum((mrec[ind + 1] - mrec[ind]) * mpre[ind + 1])))


def evaluate_maptr(
    data: EvalInputs, range_m: tuple[float, float], thresholds: Sequence[float], workers: int = 1
) -> tuple[dict[str, dict[str, float]], float, dict[str, dict[str, int]]]:
    """AP per class and threshold, mAP and the instance counts, under MapTR's protocol; ``workers``: the
    classes scored in that many processes (:mod:`.parallel`; the same result)."""
    from .parallel import map_pieces

    hx, hy = 0.5 * range_m[0], 0.5 * range_m[1]
    gt_parts, _ = clip_parts(data.gt, (-hx, -hy, hx, hy))
    ap: dict[str, dict[str, float]] = {}
    counts: dict[str, dict[str, int]] = {}
    table = np.zeros((len(thresholds), len(CLASSES)), dtype=np.float32)
    classes = list(range(len(CLASSES)))
    for c, (values, n_pred, n_gt) in zip(
        classes, map_pieces(_class_ap, (data, gt_parts, tuple(thresholds)), classes, workers)
    ):
        name = CLASSES[c]
        ap[name] = {}
        for t, threshold in enumerate(thresholds):
            table[t, c] = values[t]
            ap[name][f"{float(threshold)}"] = values[t]
        counts[name] = {"pred": n_pred, "gt": n_gt}
    return ap, float(table.mean(axis=0).mean()), counts


def _class_ap(data: EvalInputs, gt_parts: Lines, thresholds: tuple[float, ...], c: int) -> tuple[list[float], int, int]:
    """Class ``c``'s AP at each threshold over the whole dataset, and its predicted and GT instance counts."""
    pred = data.pred.select(data.pred.label == c)
    gt = gt_parts.select(gt_parts.label == c)
    best, arg = best_gt(pred, gt, float(max(thresholds)))
    # dataset order: frames in GT's sample order, rows in file order within a frame
    order = np.lexsort((pred.row, pred.frame))
    values = [voc_area_ap(pred.score[order], tp_flags(pred, best, arg, t)[order], len(gt)) for t in thresholds]
    return values, len(pred), len(gt)
