"""One sample's three heads → its map elements (see :mod:`pmapnet.vectorize` for the steps)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sdprior.classes import CLASSES
from sdprior.grid import EgoGrid

from ..config.vectorize import VectorizeConfig
from .centreline import centre_pixels, orientation
from .instances import find_instances, softmax
from .trace import _instance_space, extend_ends, join_pieces, simplify, trace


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
    instances = find_instances(probs, np.asarray(embedding), cfg)
    if instances.count == 0:
        return []
    # centre-line pixels of every class, then ONE graph for the whole sample (ids are unique over classes)
    rows_all, cols_all, ids_all = [], [], []
    for c in range(instances.ids.shape[0]):
        rows, cols = centre_pixels(instances.ids[c], probs[c + 1], cfg.ridge)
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
    lengths = np.array([np.hypot(*np.diff(line, axis=0).T).sum() for line in traced.lines])
    lines, line_ids, scores = join_pieces(
        traced.lines, traced.instance, lengths, traced.branch, piece_scores[traced.piece], grid.shape, cfg
    )
    lines = _extended(lines, line_ids, instances)
    lines = simplify(lines, cfg.simplify_px)
    res, x0, y0 = grid.resolution, 0.5 * grid.range_x, 0.5 * grid.range_y
    out = []
    for k in np.argsort(line_ids, kind="stable").tolist():  # instance ids grow with the class
        cls = CLASSES[int(instances.classes[line_ids[k] - 1])]
        xy = (lines[k] + 0.5) * res - np.array([x0, y0])
        out.append(VectorElement(cls, xy, float(np.clip(scores[k], 0.0, 1.0))))
    return out


def _extended(lines: list[np.ndarray], line_ids: np.ndarray, instances: Any) -> list[np.ndarray]:
    """:func:`~.trace.extend_ends` with each line's class's distance transform (pixels to the mask's edge)."""
    import cv2

    classes = instances.classes[line_ids - 1]
    dist = {
        int(c): cv2.distanceTransform((instances.ids[int(c)] > 0).astype(np.uint8), cv2.DIST_L2, 3)
        for c in np.unique(classes)
    }
    return extend_ends(lines, [dist[int(c)] for c in classes], instances.ids.shape[1:])


def _piece_scores(
    ids: np.ndarray, probs: np.ndarray, points: np.ndarray, node_ids: np.ndarray, node_piece: np.ndarray
) -> np.ndarray:
    """Per piece, the mean class probability over the pixels of its instance (P-MapNet's confidence); an
    instance in several pieces gives each piece the mean over the instance pixels nearest to that
    piece's centre line (its own pixels, not the other piece's)."""
    n_pieces = int(node_piece.max()) + 1
    kept = node_piece >= 0
    # the pieces of each instance: one (the usual case) -> the instance mean
    inst_of_piece = np.zeros(n_pieces, np.int64)
    inst_of_piece[node_piece[kept]] = node_ids[kept]
    n_inst = int(ids.max()) + 1
    per_instance = np.bincount(inst_of_piece[np.unique(node_piece[kept])], minlength=n_inst)
    per_instance[0] = 0
    flat_ids = ids.ravel()
    total = np.bincount(flat_ids, weights=probs[1:].ravel(), minlength=n_inst)
    mean = total / np.maximum(np.bincount(flat_ids, minlength=n_inst), 1)
    scores = mean[inst_of_piece]
    split = np.flatnonzero(per_instance > 1)
    if split.size:
        from scipy.spatial import cKDTree

        c, rows, cols = np.nonzero(np.isin(ids, split))
        pix_ids = ids[c, rows, cols]
        pix_prob = probs[c + 1, rows, cols]
        on = kept & np.isin(node_ids, split)
        pix = np.ones(pix_ids.size, bool)
        reach = float(max(ids.shape[1:]))
        tree = cKDTree(_instance_space(points[on], node_ids[on], reach))
        xy = np.column_stack([cols[pix], rows[pix]]).astype(np.float64)
        _, nearest = tree.query(_instance_space(xy, pix_ids[pix], reach))
        piece = node_piece[on][nearest]
        total = np.bincount(piece, weights=pix_prob[pix], minlength=n_pieces)
        count = np.bincount(piece, minlength=n_pieces)
        has = count > 0
        scores[has] = total[has] / count[has]
    return scores
