"""Centre-line pixels of the instances of one class, and the direction head's line orientation there.

``skeleton`` (default): the instance mask is thinned to a one-pixel centre line (sdprior's Zhang-Suen
thinning). ``nms``: P-MapNet's directional non-maximum suppression first — the class probability
(zero outside the instances) is kept where it is the maximum of a 1×5 window across columns for
instances that run along the rows (the mean over a 9×5 window exceeds that over a 5×9 one), else of a
5×1 window across rows — and the surviving ridge is thinned to one pixel. On a plateau of equal
probabilities (a confident prediction) the suppression keeps the whole width of the line, hence the
thinning after it; thinning the mask alone gives a connected centre line where the suppression can
break one up, which is why it is the default.

Touching instances of one class are first parted by a one-pixel gap (a pixel with an 8-neighbour of a
smaller id is dropped), so that thinning never draws one centre line through two instances.
"""

from __future__ import annotations

import numpy as np

#: the 8 neighbour offsets (row, column)
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def part_instances(ids: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of ``ids`` (0: none) without those that touch (8-neighbourhood) a pixel
    of another instance with a smaller id. One 3×3 minimum filter (OpenCV's erosion, exact on float32
    for ids < 2**24) of the ids with background as +inf."""
    import cv2

    keyed = np.where(ids > 0, ids, np.inf).astype(np.float32)
    smallest = cv2.erode(keyed, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    return (ids > 0) & (smallest >= keyed)


def directional_nms(prob: np.ndarray) -> np.ndarray:
    """P-MapNet's directional NMS of an (H, W) probability map (zero outside the instances): bool (H, W).
    Pools as its torch code (max pools padded with -inf, average pools zero-padded and divided by the
    whole window), in OpenCV."""
    import cv2

    p = np.ascontiguousarray(prob, dtype=np.float32)
    max_cols = cv2.dilate(p, np.ones((1, 5), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    max_rows = cv2.dilate(p, np.ones((5, 1), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    tall = cv2.boxFilter(p, -1, (5, 9), normalize=True, borderType=cv2.BORDER_CONSTANT)  # ksize = (width, height)
    wide = cv2.boxFilter(p, -1, (9, 5), normalize=True, borderType=cv2.BORDER_CONSTANT)
    runs_along_rows = tall > wide
    return np.where(runs_along_rows, max_cols - p < 1e-4, max_rows - p < 1e-4)


def centre_pixels(
    ids: np.ndarray, prob: np.ndarray, ridge: str, parted: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the centre-line pixels of the instances ``ids`` (H, W) of one class whose
    probability map is ``prob`` (H, W); ``ridge``: ``skeleton`` or ``nms`` (module docstring);
    ``parted``: :func:`part_instances` of ``ids`` when already known."""
    from sdprior.metrics import thin

    mask = part_instances(ids) if parted is None else parted
    if ridge == "nms":
        mask = mask & directional_nms(np.where(ids > 0, prob, 0.0)) & (prob > 0)
    rows, cols = np.divmod(np.flatnonzero(thin(mask) & (ids > 0)), ids.shape[1])  # np.nonzero, ~3x faster
    return rows, cols


def orientation(direction: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The direction head's line orientation at pixels (rows, cols): (angle radians in the pixel frame
    (column, row), which is the ego frame's (x, y), CCW; modulo pi is what matters), confidence in [0, 1]
    (1 - the soft-max probability of the head's background channel 0). ``direction``: (1 + K, H, W)
    logits, channel k + 1 the heading class k centred on k·360/K degrees."""
    # direction[:, rows, cols] as a gather of flat indices (numpy's 2-index fancy indexing is ~3x slower)
    flat = np.asarray(direction).reshape(direction.shape[0], -1)
    logits = np.take(flat, rows * direction.shape[2] + cols, axis=1).astype(np.float32, copy=False)  # (1 + K, n)
    e = np.exp(logits - logits.max(axis=0, keepdims=True))
    p = e / e.sum(axis=0, keepdims=True)
    k = direction.shape[0] - 1
    top = p[1:].argmax(axis=0)
    return top * (2.0 * np.pi / k), 1.0 - p[0]
