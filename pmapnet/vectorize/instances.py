"""Instances of one sample: per class a cleaned binary mask, split into instances by clustering the
instance embedding (HDMapNet/P-MapNet's ``LaneNetPostProcessor``).

Per class ``c``: the arg-max mask of the soft-max probabilities → ``MORPH_CLOSE`` with a ``close_px``
ellipse → 8-connected components of at most ``min_area_px`` pixels removed (unless they touch another
class: a line cut short by the lines crossing it) → DBSCAN (:func:`dbscan`,
``dbscan_eps``, ``dbscan_min_samples``) on the standardised embedding of the remaining pixels; noise
pixels belong to no instance. Instance ids are int32, numbered 1, 2, ... across the classes of the
sample (no uint8 limit, no limit on their number). Two changes to P-MapNet's clustering:

- **The scaler's floor** (``dbscan_min_scale``). StandardScaler divides each embedding dimension by its
  spread over the class's pixels. When a class holds one instance (one ped crossing in view) that
  spread is the instance's own noise, which scaling blows up to unit variance: in 16 dimensions its
  pixels end up ~5.7 apart, DBSCAN (eps 1.5) calls every one noise and the instance vanishes. Dividing
  by at least ``dbscan_min_scale`` (default 1.0 embedding unit: twice the discriminative loss's pull
  margin ``delta_v`` = 0.5, within which the loss leaves an instance's pixels) keeps it whole; between
  several instances (spreads of several units) it changes nothing. 0 is P-MapNet's scaler exactly.
- **Pooling** (:func:`pool_pixels`). DBSCAN's cost is the size of its neighbourhoods: a class of a
  200×400 sample holds up to ~16 000 pixels that the loss packs into tight clusters, so each pixel has
  thousands of neighbours (millions of pairs: 0.3-3 s per class on one core, with scikit-learn or
  scipy). Pixels of a ``dbscan_pool_px`` tile whose embeddings lie within ``dbscan_pool_tol`` (default
  0.75 = ``dbscan_eps`` / 2) of a seed pixel's are one point weighing their number: they are all DBSCAN
  neighbours of one another, ``dbscan_min_samples`` still counts pixels (DBSCAN with sample weights),
  and pixels that agree with no seed are clustered one by one. On the oracle heads of the fixtures the
  labels equal scikit-learn's per-pixel DBSCAN; ``dbscan_pool_px = 1`` is P-MapNet's DBSCAN exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config.vectorize import VectorizeConfig


@dataclass(frozen=True)
class Instances:
    """The instances of one sample: ``ids`` (C, H, W) int32, per class (0 divider, 1 ped_crossing,
    2 boundary) the instance of each pixel (0: none; ids unique over the classes: class masks may
    overlap after closing), ``classes`` (K,) int: the class of instance ``k + 1``, and ``masks``
    (C, H, W) bool: each class's cleaned mask (closed, small components removed)."""

    ids: np.ndarray
    classes: np.ndarray
    masks: np.ndarray

    @property
    def count(self) -> int:
        return int(self.classes.size)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Soft-max over axis 0 of (C, H, W) logits, float32."""
    x = np.asarray(logits, dtype=np.float32)
    e = x - x.max(axis=0, keepdims=True)
    np.exp(e, out=e)  # in place: one (C, H, W) temporary instead of three
    e /= e.sum(axis=0, keepdims=True)
    return e


def class_mask(label: np.ndarray, channel: int, cfg: VectorizeConfig) -> np.ndarray:
    """The cleaned (H, W) bool mask of ``channel`` of the arg-max ``label`` map: closed, and 8-connected
    components of at most ``min_area_px`` pixels removed (P-MapNet's morphology and component filter) —
    except those that touch another class's pixels: a line cut into short pieces by the lines crossing
    it (a divider between the two sides of a ped crossing) is not speckle."""
    import cv2

    mask = (label == channel).astype(np.uint8)
    if cfg.close_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.close_px, cfg.close_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    if cfg.min_area_px > 0 and mask.any():
        # the areas by a bincount: OpenCV's labelling with statistics is ~5x slower than without
        n, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
        on = mask > 0
        area = np.bincount(labels[on], minlength=n)  # over the mask's pixels only: the background's is unused
        others = ((label > 0) & (label != channel)).astype(np.uint8)
        near_others = cv2.dilate(others, np.ones((3, 3), np.uint8)) > 0
        touching = np.bincount(labels[near_others & on], minlength=n) > 0
        keep = (area > cfg.min_area_px) | touching
        if keep[1:].all():  # nothing removed (the usual case): no look-up of every pixel's component
            return on
        keep[0] = False
        return keep[labels]
    return mask.astype(bool)


#: seeding rounds of :func:`pool_pixels` (a tile where more instances meet keeps the rest as single pixels)
POOL_ROUNDS = 4


def pool_pixels(
    rows: np.ndarray, cols: np.ndarray, scaled: np.ndarray, block: int, tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels pooled for DBSCAN. In each ``block`` × ``block`` tile, the first pixel not yet pooled is a
    seed and the tile's unpooled pixels whose (scaled) embedding lies within ``tol`` of the seed's become
    one point: their mean, weighted by their number (so every pixel is within 2 × ``tol`` of its point);
    :data:`POOL_ROUNDS` rounds (one per instance meeting in a tile), then the rest stay single pixels.
    Returns (points (m, E), weights (m,), the point of each pixel (n,))."""
    n = rows.size
    if block <= 1 or n == 0:
        return scaled, np.ones(n, np.int64), np.arange(n)
    tile = (rows // block).astype(np.int64) * (int(cols.max()) // block + 1) + cols // block
    # one stable sort by tile: the free pixels of a tile stay contiguous, in pixel order, every round
    order = np.argsort(tile, kind="stable")
    sorted_tile = tile[order]
    # the (E, n) layout, each dimension contiguous (standard_scale's output is its transpose: no copy)
    columns = np.ascontiguousarray(np.asarray(scaled).T)
    group = np.full(n, -1, np.int64)  # per sorted position: the seed's pixel index
    free = np.arange(n)
    for round_ in range(POOL_ROUNDS):
        if round_:
            free = free[group[free] < 0]
        if free.size == 0:
            break
        t = sorted_tile[free]
        first = np.r_[True, t[1:] != t[:-1]]
        seed = order[free[np.flatnonzero(first)[np.cumsum(first) - 1]]]  # per free position: its seed pixel
        if round_:
            d = np.take(columns, order[free], axis=1)
            d -= np.take(columns, seed, axis=1)
        else:  # every pixel is free: the differences in pixel order, then put in sorted order
            seed_of_pixel = np.empty(n, np.int64)
            seed_of_pixel[order] = seed
            d = np.take(columns, seed_of_pixel, axis=1)
            np.subtract(columns, d, out=d)
        near = np.square(d, out=d).sum(axis=0) <= tol * tol
        if not round_:
            near = near[order]
        group[free[near]] = seed[near]  # a group is named by its seed pixel
    by_pixel = np.empty(n, np.int64)
    by_pixel[order] = group
    alone = by_pixel < 0
    by_pixel[alone] = np.flatnonzero(alone)
    # points numbered in the order of their names (np.unique's inverse), by a cumulative count: names are < n
    named = np.zeros(n, bool)
    named[by_pixel] = True
    point = (np.cumsum(named) - 1)[by_pixel]
    weight = np.bincount(point)
    # per-dimension weighted bincounts: the sums of each point's pixels without sorting them
    sums = np.stack([np.bincount(point, weights=column, minlength=weight.size) for column in columns], axis=1)
    return sums / weight[:, None], weight, point


def dbscan(points: np.ndarray, weight: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (m,) of weighted ``points`` (m, E): scikit-learn's ``DBSCAN(eps, min_samples)
    .fit_predict(points, sample_weight=weight)``, the same labels, vectorised on scipy.

    Hand-written because scikit-learn sums each point's neighbour weights in a Python loop (about 30 µs a
    point: 0.1-0.3 s for one class of a 200×400 sample); the definition is reproduced exactly (tested
    against scikit-learn): neighbours are the points within ``eps`` (inclusive) and the point itself; a
    point is core when its neighbours weigh at least ``min_samples``; clusters are the connected core
    points, numbered by their first core point (scikit-learn expands clusters in that order); a non-core
    point with a core neighbour joins the lowest-numbered cluster among them (the first expansion that
    reaches it); the rest is noise (-1)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    m = points.shape[0]
    # an unbalanced tree (sliding-midpoint splits) builds and queries ~20% faster here; the same pairs (their
    # order may differ: the masses below sum whole pixel counts, exact in any order, except in
    # capped_dbscan's fractional weights, where a mass may move in its last bit)
    pairs = cKDTree(points, balanced_tree=False).query_pairs(eps, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    mass = weight + np.bincount(i, weights=weight[j], minlength=m)
    core = mass >= min_samples
    # the core-core pairs once each (an undirected graph), built as CSR directly: rows by a stable sort,
    # which skips scipy's COO -> CSR conversion and duplicate check
    a, b = pairs[:, 0], pairs[:, 1]
    linked = core[a] & core[b]
    a, b = a[linked], b[linked]
    # a stable sort of 16-bit keys is numpy's radix sort (~8x faster than of int64 keys)
    by_row = np.argsort(a.astype(np.int16) if m < 2**15 else a, kind="stable")
    indptr = np.r_[0, np.cumsum(np.bincount(a, minlength=m))].astype(np.int32)
    graph = csr_matrix((np.ones(a.size), b[by_row].astype(np.int32), indptr), shape=(m, m))
    _, component = connected_components(graph, directed=False)
    labels = np.full(m, -1, np.int64)
    if not core.any():
        return labels
    # clusters numbered in the order of their first core point
    roots = np.full(component.max() + 1, m, np.int64)
    np.minimum.at(roots, component[core], np.flatnonzero(core))
    used = np.flatnonzero(roots < m)
    number = np.full(roots.size, -1, np.int64)
    number[used[np.argsort(roots[used])]] = np.arange(used.size)
    labels[core] = number[component[core]]
    border = ~core[i] & core[j]  # i is not core, its neighbour j is
    if border.any():
        best = np.full(m, np.iinfo(np.int64).max, np.int64)
        np.minimum.at(best, i[border], labels[j[border]])
        reached = best < np.iinfo(np.int64).max
        labels[reached] = best[reached]
    return labels


def cluster_embedding(features: np.ndarray, rows: np.ndarray, cols: np.ndarray, cfg: VectorizeConfig) -> np.ndarray:
    """DBSCAN labels (n,) of the (n, E) embedding ``features`` of pixels (rows, cols) after StandardScaler
    (-1: noise). Pixels are pooled first (:func:`pool_pixels`, ``dbscan_pool_px`` / ``dbscan_pool_tol``)
    and each point weighs its pixels, so ``dbscan_min_samples`` still counts pixels; with
    ``dbscan_pool_px = 1`` this is P-MapNet's per-pixel DBSCAN exactly. Fewer pixels than
    ``dbscan_min_samples`` cannot hold a core point: all noise."""
    n = features.shape[0]
    if n < cfg.dbscan_min_samples:
        return np.full(n, -1, np.int64)
    scaled = standard_scale(features, cfg.dbscan_min_scale)
    points, weight, point = pool_pixels(rows, cols, scaled, cfg.dbscan_pool_px, cfg.dbscan_pool_tol)
    m = points.shape[0]
    if cfg.dbscan_max_points and m > cfg.dbscan_max_points:
        return capped_dbscan(points, weight.astype(np.float64), cfg)[point]
    return dbscan(points, weight.astype(np.float64), cfg.dbscan_eps, cfg.dbscan_min_samples)[point]


def capped_dbscan(points: np.ndarray, weight: np.ndarray, cfg: VectorizeConfig) -> np.ndarray:
    """DBSCAN of more points than ``dbscan_max_points`` (embeddings that pooling could not merge: a model
    that has not learnt them, whose neighbourhoods would cost minutes and gigabytes): DBSCAN of a seeded
    random subset of ``dbscan_max_points`` points, each weighing its share of the whole (so
    ``dbscan_min_samples`` still counts pixels), then every point takes the label of its nearest subset
    point within ``dbscan_eps`` (noise beyond). Warned about (:class:`VectorizeWarning`)."""
    import warnings

    m, k = points.shape[0], cfg.dbscan_max_points
    warnings.warn(  # one text for all samples, so that it is shown once
        f"a class's pooled embedding points exceed vectorize.dbscan_max_points = {k}: DBSCAN runs on a seeded "
        "subset (the embedding looks untrained)",
        VectorizeWarning,
        stacklevel=4,
    )
    rng = np.random.default_rng(0)
    subset = np.sort(rng.choice(m, size=k, replace=False))
    share = weight.sum() / weight[subset].sum()
    labels = dbscan(points[subset], weight[subset] * share, cfg.dbscan_eps, cfg.dbscan_min_samples)
    out = np.full(m, -1, np.int64)
    ref = points[subset].astype(np.float32)
    ref_sq = np.einsum("ij,ij->i", ref, ref)
    for start in range(0, m, 2048):  # nearest subset point by BLAS distances, in blocks
        block = points[start : start + 2048].astype(np.float32)
        d2 = ref_sq[None, :] - 2.0 * block @ ref.T + np.einsum("ij,ij->i", block, block)[:, None]
        nearest = d2.argmin(axis=1)
        close = d2[np.arange(len(block)), nearest] <= cfg.dbscan_eps**2 + 1e-9
        out[start : start + len(block)] = np.where(close, labels[nearest], -1)
    return out


class VectorizeWarning(UserWarning):
    """The post-processing met input it handles approximately (see :func:`capped_dbscan`)."""


def standard_scale(features: np.ndarray, min_scale: float = 0.0) -> np.ndarray:
    """Per feature, minus the mean, divided by the (population) standard deviation or ``min_scale`` where
    that is larger; float64. ``min_scale = 0`` is scikit-learn's ``StandardScaler().fit_transform``
    (to rounding; a zero deviation counts as 1)."""
    # on the (E, n) transpose, where each feature is contiguous (the features are a transposed gather)
    x = np.array(np.asarray(features).T, dtype=np.float64, order="C")
    n = x.shape[1]
    x -= x.sum(axis=1, keepdims=True) / n
    std = np.sqrt(np.einsum("ij,ij->i", x, x) / n)
    std = np.where(std < 10 * np.finfo(np.float64).eps, 1.0, std)
    x /= np.maximum(std, min_scale)[:, None]
    return x.T


def _small_instances(
    labels: np.ndarray, features: np.ndarray, rows: np.ndarray, cols: np.ndarray, cfg: VectorizeConfig
) -> np.ndarray:
    """``labels`` with DBSCAN's noise clustered again with ``dbscan_small_px`` as ``min_samples``: an
    instance with fewer pixels than ``dbscan_min_samples`` (a lane divider that reaches 1 m into the
    patch: ~40 px at 0.15 m) has no core point and would be lost as noise. The new clusters are
    numbered after the first pass's. More noise pixels than ``dbscan_max_points`` (an untrained
    embedding) are left as they are."""
    noise = np.flatnonzero(labels < 0)
    if cfg.dbscan_small_px <= 0 or cfg.dbscan_small_px >= cfg.dbscan_min_samples or noise.size < cfg.dbscan_small_px:
        return labels
    if cfg.dbscan_max_points and noise.size > cfg.dbscan_max_points:
        return labels  # noise by the thousand is an embedding not learnt, not small instances
    from dataclasses import replace

    small = cluster_embedding(
        features[noise], rows[noise], cols[noise], replace(cfg, dbscan_min_samples=cfg.dbscan_small_px)
    )
    out = labels.copy()
    found = small >= 0
    out[noise[found]] = small[found] + (int(labels.max()) + 1)
    return out


def arg_max(scores: np.ndarray) -> np.ndarray:
    """``scores.argmax(axis=0)`` of (C, H, W) scores, int64 (ties: the first channel), by C - 1 plane
    comparisons: numpy's arg-max across the leading axis of a few planes is ~10x slower."""
    best = scores[0].copy()
    label = np.zeros(scores.shape[1:], np.int64)
    for c in range(1, scores.shape[0]):
        better = scores[c] > best
        label[better] = c
        np.maximum(best, scores[c], out=best)
    return label


def find_instances(
    probs: np.ndarray, embedding: np.ndarray, cfg: VectorizeConfig, label: np.ndarray | None = None
) -> Instances:
    """:class:`Instances` of one sample from (1 + C, H, W) probabilities (channel 0 background) and the
    (E, H, W) instance embedding (``label``: the arg-max of ``probs`` when already known)."""
    n_classes = probs.shape[0] - 1
    h, w = probs.shape[1:]
    label = arg_max(probs) if label is None else label
    ids = np.zeros((n_classes, h, w), np.int32)
    masks = np.zeros((n_classes, h, w), bool)
    classes: list[np.ndarray] = []
    next_id = 1
    by_pixel = embedding.reshape(embedding.shape[0], -1)  # (E, H·W)
    for c in range(n_classes):
        mask = class_mask(label, c + 1, cfg)
        masks[c] = mask
        # only the class's own arg-max pixels are clustered: pixels the closing added carry no embedding of
        # the class (the loss never saw them) and would form clusters of their own; they take the instance
        # of a clustered neighbour instead (a max filter of the size of the closing kernel)
        own = mask & (label == c + 1)
        flat = np.flatnonzero(own)
        rows, cols = np.divmod(flat, w)  # np.nonzero(own), ~3x faster
        if rows.size == 0:
            continue
        features = np.take(by_pixel, flat, axis=1).T  # embedding[:, rows, cols].T, faster
        labels = cluster_embedding(features, rows, cols, cfg)
        labels = _small_instances(labels, features, rows, cols, cfg)
        found = labels >= 0
        if not found.any():
            continue
        # DBSCAN numbers its clusters 0..k-1 densely; shift them past the ids already given
        k = int(labels.max()) + 1
        # by flat index into a view of the (contiguous) plane: ~3x faster than ids[c, rows, cols]
        ids[c].reshape(-1)[flat[found]] = labels[found].astype(np.int32) + next_id
        added = mask & ~own
        if added.any() and cfg.close_px > 1:
            import cv2

            kernel = np.ones((cfg.close_px, cfg.close_px), np.uint8)
            grown = cv2.dilate(ids[c].astype(np.float32), kernel).astype(np.int32)  # ids < 2**24: exact
            ids[c][added] = grown[added]
        classes.append(np.full(k, c, np.int64))
        next_id += k
    return Instances(ids, np.concatenate(classes) if classes else np.zeros(0, np.int64), masks)
