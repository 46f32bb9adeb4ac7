"""One sample's three heads → its map elements (see :mod:`pmapnet.vectorize` for the steps)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sdprior.classes import CLASSES
from sdprior.grid import EgoGrid

from ..config.vectorize import VectorizeConfig
from .centreline import centre_pixels, orientation, part_instances
from .cover import covered, extend_ends
from .instances import arg_max, find_instances, softmax
from .trace import join_pieces, simplify, trace


@dataclass(frozen=True)
class VectorElement:
    """One predicted map element: ``cls`` (a name of :data:`sdprior.classes.CLASSES`), ``points`` (K, 2)
    float64 ego metres (x forward, y left; K >= 2; a ring repeats its first point last) and ``score``
    in [0, 1] (the mean probability of its class over the pixels of its piece of the instance)."""

    cls: str
    points: np.ndarray
    score: float


def vectorize_heads(
    seg: np.ndarray,
    embedding: np.ndarray,
    direction: np.ndarray,
    grid: EgoGrid,
    cfg: VectorizeConfig | None = None,
) -> list[VectorElement]:
    """The map elements of one sample from its heads: ``seg`` (1 + C, H, W) segmentation logits (channel
    0 background, then :data:`~sdprior.classes.CLASSES`), ``embedding`` (E, H, W) instance embedding,
    ``direction`` (1 + K, H, W) direction logits (channel 0 background); ``grid`` the sample's
    :class:`~sdprior.grid.EgoGrid`. Elements are listed class by class, then by instance and piece."""
    cfg = cfg or VectorizeConfig()
    probs = softmax(seg)
    label = arg_max(probs)
    instances = find_instances(probs, np.asarray(embedding), cfg, label)
    if instances.count == 0:
        return []
    # centre-line pixels of every class, then ONE graph for the whole sample (ids are unique over classes)
    rows_all, cols_all, ids_all = [], [], []
    parted = [part_instances(class_ids) for class_ids in instances.ids]  # also the ends' half widths
    for c in range(instances.ids.shape[0]):
        rows, cols = centre_pixels(instances.ids[c], probs[c + 1], cfg.ridge, parted[c])
        rows_all.append(rows)
        cols_all.append(cols)
        ids_all.append(instances.ids[c, rows, cols])
    rows, cols, ids = np.concatenate(rows_all), np.concatenate(cols_all), np.concatenate(ids_all)
    points = np.column_stack([cols, rows]).astype(np.float64)
    theta, conf = orientation(np.asarray(direction), rows, cols)
    traced = trace(points, ids, theta, conf, cfg)
    if not traced.lines:
        return []
    piece_scores = _piece_scores(instances.ids, probs, points, ids, traced.node_piece)
    lengths = _lengths(traced.lines)
    pieces = _extended(traced.lines, traced.instance, traced.branch, instances, label, parted)
    lines, line_ids, scores = join_pieces(
        pieces,
        traced.instance,
        lengths,
        traced.branch,
        piece_scores[traced.piece],
        grid.shape,
        cfg,
        bridgeable=_bridgeable(label, cfg),
    )
    lines, line_ids, scores = _with_short_instances(lines, line_ids, scores, instances, probs, cfg)
    lines, line_ids, scores = _without_edge_slivers(lines, line_ids, scores, grid.shape)
    lines = simplify(lines, cfg.simplify_px)
    res, x0, y0 = grid.resolution, 0.5 * grid.range_x, 0.5 * grid.range_y
    out = []
    for k in np.argsort(line_ids, kind="stable").tolist():  # instance ids grow with the class
        cls = CLASSES[int(instances.classes[line_ids[k] - 1])]
        xy = (lines[k] + 0.5) * res - np.array([x0, y0])
        out.append(VectorElement(cls, xy, float(np.clip(scores[k], 0.0, 1.0))))
    return out


def _lengths(lines: list[np.ndarray]) -> np.ndarray:
    """(L,) the length (pixels) of each polyline: its segment lengths summed, the segments of all lines
    computed at once on the stacked points (one numpy call per line is most of the time)."""
    if not lines:
        return np.zeros(0)
    stacked = np.concatenate(lines)
    step = stacked[1:] - stacked[:-1]
    segment = np.hypot(step[:, 0], step[:, 1])  # the k-th line's: segment[start : start + len - 1]
    ends = np.cumsum([len(line) for line in lines]).tolist()
    return np.array([segment[end - len(line) : end - 1].sum() for line, end in zip(lines, ends)])


#: a line whose every point lies this close to one patch edge (pixels, from the outermost pixel centres)
#: is the inner rim of a line that runs just outside the patch: its raster reaches a pixel or two in
EDGE_SLIVER_PX = 1.0


def _without_edge_slivers(
    lines: list[np.ndarray], line_ids: np.ndarray, scores: np.ndarray, shape: tuple[int, int]
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """``lines`` without those that run along a patch edge within :data:`EDGE_SLIVER_PX` of it for their
    whole length: a line whose centre lies just outside the patch shows as a band 1-2 px wide along the
    edge, and the GT (cut to the patch) has no element there."""
    h, w = shape
    keep = []
    for k, line in enumerate(lines):
        col, row = line[:, 0], line[:, 1]
        sliver = (
            (col <= EDGE_SLIVER_PX).all()
            or (row <= EDGE_SLIVER_PX).all()
            or (col >= w - 1 - EDGE_SLIVER_PX).all()
            or (row >= h - 1 - EDGE_SLIVER_PX).all()
        )
        if not sliver:
            keep.append(k)
    if len(keep) == len(lines):
        return lines, line_ids, scores
    return [lines[k] for k in keep], line_ids[keep], scores[keep]


def _with_short_instances(
    lines: list[np.ndarray],
    line_ids: np.ndarray,
    scores: np.ndarray,
    instances: Any,
    probs: np.ndarray,
    cfg: VectorizeConfig,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """``lines`` plus a straight segment for each instance that gave no line: one barely longer than its
    width (a line reaching ~1 m into the patch), which thinning shrinks to a dot. The segment runs along
    the principal axis of its pixels, between their extremes less the round caps (half the width);
    kept when at least ``min_length_px`` long. Score: the instance's mean class probability."""
    ids = instances.ids
    lost = np.ones(instances.count + 1, bool)
    lost[0] = False
    lost[line_ids] = False
    if not lost.any():
        return lines, line_ids, scores
    flat = ids.ravel()
    nonzero = np.flatnonzero(flat != 0)  # of a bool array: ~4x faster than of the int ids
    chosen = nonzero[lost[flat[nonzero]]]
    if chosen.size == 0:
        return lines, line_ids, scores
    owner = flat[chosen]
    _, rows, cols = np.unravel_index(chosen, ids.shape)
    prob = probs[1:].reshape(-1)[chosen]
    order = np.argsort(owner, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(owner[order]) != 0])
    new_lines, new_ids, new_scores = list(lines), list(line_ids.tolist()), list(scores.tolist())
    for group in np.split(order, starts[1:]):
        if group.size < max(cfg.dbscan_small_px, 3):
            continue
        xy = np.column_stack([cols[group], rows[group]]).astype(np.float64)
        centre = xy.mean(axis=0)
        _, vectors = np.linalg.eigh(np.cov((xy - centre).T))
        major, minor = vectors[:, 1], vectors[:, 0]
        along, across = (xy - centre) @ major, (xy - centre) @ minor
        cap = 0.5 * float(across.max() - across.min())
        low, high = float(along.min()) + cap, float(along.max()) - cap
        if high - low < cfg.min_length_px:
            continue
        new_lines.append(np.array([centre + low * major, centre + high * major]))
        new_ids.append(int(owner[group[0]]))
        new_scores.append(float(prob[group].mean()))
    return new_lines, np.array(new_ids, np.int64), np.array(new_scores, np.float64)


def _extended(
    lines: list[np.ndarray],
    line_ids: np.ndarray,
    branch: np.ndarray,
    instances: Any,
    label: np.ndarray,
    parted: list[np.ndarray],
) -> list[np.ndarray]:
    """:func:`~.cover.extend_ends` of the main lines (a branch's inner end is on its line), with each
    line's class's distance transform (pixels to the edge of its instance: touching instances parted,
    ``parted[c]`` = :func:`~.centreline.part_instances` of class ``c``'s ids)."""
    import cv2

    classes = instances.classes[line_ids - 1]
    dist = {int(c): cv2.distanceTransform(parted[int(c)].astype(np.uint8), cv2.DIST_L2, 3) for c in np.unique(classes)}
    instance = np.zeros(label.shape, np.int64)
    for c in range(instances.ids.shape[0]):
        own = label == c + 1
        instance[own] = instances.ids[c][own]
    mains = np.flatnonzero(~branch)
    moved = extend_ends(
        [lines[k] for k in mains],
        line_ids[mains],
        classes[mains] + 1,
        label,
        instance,
        [dist[int(classes[k])] for k in mains],
    )
    out = list(lines)
    for k, line in zip(mains.tolist(), moved):
        out[k] = line
    return out


def _bridgeable(label: np.ndarray, cfg: VectorizeConfig) -> Any:
    """The test :func:`~.trace.join_pieces` applies to gaps longer than ``join_px``: at most
    ``cover_join_px`` long and covered by some class's pixels (:func:`~.cover.covered`)."""
    if cfg.cover_join_px <= 0:
        return None

    def test(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ok = np.hypot(*(b - a).T) <= cfg.cover_join_px
        out = np.zeros(a.shape[0], bool)
        if ok.any():
            out[ok] = covered(label, a[ok], b[ok]) >= cfg.cover_fraction
        return out

    return test


def _piece_scores(
    ids: np.ndarray, probs: np.ndarray, points: np.ndarray, node_ids: np.ndarray, node_piece: np.ndarray
) -> np.ndarray:
    """Per piece, the mean class probability over the pixels of its instance (P-MapNet's confidence); an
    instance in several pieces gives each piece the mean over the instance's pixels within 2 px of that
    piece's centre line (a 5 × 5 window: a line's width), its own pixels, not the other pieces'."""
    import cv2

    n_pieces = int(node_piece.max()) + 1
    kept = node_piece >= 0
    # the pieces of each instance: one (the usual case) -> the instance mean
    inst_of_piece = np.zeros(n_pieces, np.int64)
    inst_of_piece[node_piece[kept]] = node_ids[kept]
    n_inst = int(ids.max()) + 1
    per_instance = np.bincount(inst_of_piece[np.unique(node_piece[kept])], minlength=n_inst)
    per_instance[0] = 0
    flat_ids = ids.ravel()
    on_instance = np.flatnonzero(flat_ids != 0)  # sums over the instance pixels only (most pixels have none)
    members = flat_ids[on_instance]
    total = np.bincount(members, weights=probs[1:].reshape(-1)[on_instance], minlength=n_inst)
    mean = total / np.maximum(np.bincount(members, minlength=n_inst), 1)
    scores = mean[inst_of_piece]
    split = np.flatnonzero(per_instance > 1)
    if split.size:
        is_split = np.zeros(n_inst, bool)
        is_split[split] = True
        on = kept & is_split[node_ids]
        rows, cols = points[on, 1].astype(np.int64), points[on, 0].astype(np.int64)
        mass = np.zeros(rows.size)
        weight = np.zeros(rows.size)
        node = node_ids[on]
        split_weight = is_split.astype(np.float32)  # looked up as float32 (np.take): no bool plane to convert
        for c in range(ids.shape[0]):
            # windowed sums over the pixels of the class's split instances (where two of them touch, a
            # window near both counts both: a few pixels of a line's width)
            here = ids[c][rows, cols] == node
            if not here.any():
                continue
            member = np.take(split_weight, ids[c])
            prob = probs[c + 1] * member
            for into, plane in ((mass, prob), (weight, member)):
                summed = cv2.boxFilter(plane, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
                into[here] = summed[rows[here], cols[here]]
        piece = node_piece[on]
        total = np.bincount(piece, weights=mass, minlength=n_pieces)
        count = np.bincount(piece, weights=weight, minlength=n_pieces)
        has = count > 0
        scores[has] = total[has] / count[has]
    return scores
