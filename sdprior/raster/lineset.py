"""Line sets: polylines pre-split into short straight pieces with a spatial index, built once per map.

Rasterising a patch needs only the geometry near it. A :class:`LineSet` stores every polyline of a map
as straight pieces (no piece longer than ``max_piece_m``), in flat numpy arrays, with a shapely
``STRtree`` over them; one query with the boxes of all patches of a batch returns the (patch, piece)
pairs to draw. Per-sample cost then depends on the geometry near the patch, not on the city's size.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

#: longest straight piece (metres) a line set keeps: long segments are cut so that a patch query
#: returns little geometry far outside the patch and fixed-point pixel coordinates stay small
MAX_PIECE_M = 50.0


@dataclass(frozen=True, eq=False)
class LineSet:
    """Straight pieces of a set of city-frame polylines (metres), with a spatial index.

    ``starts``/``ends`` (M, 2): piece end points; ``line`` (M,): index of the source polyline;
    ``label`` (M,): integer label of the source polyline (category or HD class); ``heading_deg`` (M,):
    city-frame direction of the piece, degrees counter-clockwise from east, in [0, 360); ``bounds``:
    (xmin, ymin, xmax, ymax) of all pieces, city metres (``None`` for an empty set).
    """

    starts: np.ndarray
    ends: np.ndarray
    line: np.ndarray
    label: np.ndarray
    heading_deg: np.ndarray
    n_lines: int
    tree: shapely.STRtree | None
    bounds: tuple[float, float, float, float] | None = None

    @classmethod
    def build(
        cls,
        lines: Sequence[np.ndarray],
        labels: Sequence[int] | np.ndarray | None = None,
        max_piece_m: float = MAX_PIECE_M,
    ) -> LineSet:
        """Split ``lines`` ((K, 2) arrays, city metres) into pieces and index them.

        Zero-length segments are dropped; segments longer than ``max_piece_m`` are cut into equal parts.
        """
        labels = np.zeros(len(lines), dtype=np.int64) if labels is None else np.asarray(labels, dtype=np.int64)
        arrays = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
        if not arrays or sum(len(a) for a in arrays) == 0:
            return cls._empty(len(arrays))
        coords = np.concatenate(arrays)
        owner = np.repeat(np.arange(len(arrays)), [len(a) for a in arrays])
        # a segment joins consecutive vertices of the same line
        same = owner[1:] == owner[:-1]
        seg_start, seg_end, seg_line = coords[:-1][same], coords[1:][same], owner[:-1][same]
        length = np.hypot(*(seg_end - seg_start).T)
        keep = length > 0
        seg_start, seg_end, seg_line, length = seg_start[keep], seg_end[keep], seg_line[keep], length[keep]
        if len(seg_start) == 0:
            return cls._empty(len(arrays))
        # cut long segments into n equal pieces: piece k of a segment spans fractions [k/n, (k+1)/n]
        n_pieces = np.maximum(1, np.ceil(length / max_piece_m).astype(np.int64))
        seg_of_piece = np.repeat(np.arange(len(seg_start)), n_pieces)
        first_piece = np.cumsum(n_pieces) - n_pieces
        k = np.arange(len(seg_of_piece)) - first_piece[seg_of_piece]
        n = n_pieces[seg_of_piece]
        t0, t1 = (k / n)[:, None], ((k + 1) / n)[:, None]
        a, b = seg_start[seg_of_piece], seg_end[seg_of_piece]
        starts, ends = a + (b - a) * t0, a + (b - a) * t1
        ends[k == n - 1] = b[k == n - 1]  # exact vertex at the end of each segment
        delta = seg_end - seg_start
        heading = np.degrees(np.arctan2(delta[:, 1], delta[:, 0])) % 360.0
        line = seg_line[seg_of_piece]
        tree = shapely.STRtree(shapely.linestrings(np.stack((starts, ends), axis=1)))
        both = np.concatenate((starts, ends))
        bounds = (*both.min(axis=0).tolist(), *both.max(axis=0).tolist())
        return cls(starts, ends, line, labels[line], heading[seg_of_piece], len(arrays), tree, bounds)

    @classmethod
    def _empty(cls, n_lines: int) -> LineSet:
        empty2 = np.zeros((0, 2))
        empty = np.zeros(0, dtype=np.int64)
        return cls(empty2, empty2, empty, empty, np.zeros(0), n_lines, None)

    def __len__(self) -> int:
        return len(self.starts)

    def query(self, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pieces whose bounding box meets each box (N, 4) = (xmin, ymin, xmax, ymax), city metres.

        Returns (box index, piece index) pair arrays, sorted by box index. One STRtree query serves the
        whole batch.
        """
        if self.tree is None or len(boxes) == 0:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        pairs = self.tree.query(shapely.box(boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]))
        return pairs[0].astype(np.int64), pairs[1].astype(np.int64)


# owner id -> (weak reference to the owner, content token, line set)
_CACHE: dict[int, tuple[Callable[[], Any], Hashable, LineSet]] = {}


def cached_lineset(owner: Any, token: Hashable, build: Callable[[], LineSet]) -> LineSet:
    """The line set of ``owner`` (an SD or HD map object), built by ``build()`` on first use.

    The cache entry lives as long as ``owner`` does (weak reference) and is rebuilt when ``token`` (a
    cheap fingerprint of the owner's content, e.g. its line count) changes. Objects that cannot be
    weakly referenced are not cached.
    """
    key = id(owner)
    entry = _CACHE.get(key)
    if entry is not None and entry[0]() is owner and entry[1] == token:
        return entry[2]
    lineset = build()
    try:
        ref = weakref.ref(owner)
    except TypeError:
        return lineset
    if entry is None or entry[0]() is not owner:
        weakref.finalize(owner, _CACHE.pop, key, None)
    _CACHE[key] = (ref, token, lineset)
    return lineset
