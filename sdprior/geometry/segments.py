"""One segment index for every spatial query: polylines split into short straight pieces, indexed once
with a shapely STRtree, answering box queries (which pieces meet these patches?) and nearest queries
(which point of any line is nearest to these points?), both vectorised over a batch."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

#: longest straight piece (metres) kept by default: long segments are cut so that a patch query returns
#: little geometry far outside the patch and fixed-point pixel coordinates stay small
MAX_PIECE_M = 50.0


@dataclass(frozen=True, eq=False)
class SegmentIndex:
    """Straight pieces of a set of polylines (metres, any planar frame), with a spatial index.

    ``starts``/``ends`` (M, 2): piece end points; ``line`` (M,): index of the source polyline;
    ``label`` (M,): integer label of the source polyline (category, HD class...); ``heading_deg`` (M,):
    direction of the piece, degrees counter-clockwise from +x, in [0, 360); ``n_lines``: polylines given;
    ``bounds``: (xmin, ymin, xmax, ymax) of all pieces (``None`` when empty).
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
        lines: Sequence[Any],
        labels: Sequence[int] | np.ndarray | None = None,
        max_piece_m: float | None = MAX_PIECE_M,
    ) -> SegmentIndex:
        """Split ``lines`` ((K, 2) arrays) into pieces and index them.

        Zero-length segments are dropped; segments longer than ``max_piece_m`` are cut into equal parts
        (``None``: never cut).
        """
        labels = np.zeros(len(lines), dtype=np.int64) if labels is None else np.asarray(labels, dtype=np.int64)
        arrays = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
        if not arrays or sum(len(a) for a in arrays) == 0:
            return cls._empty(len(arrays))
        coords = np.concatenate(arrays)
        owner = np.repeat(np.arange(len(arrays)), [len(a) for a in arrays])
        same = owner[1:] == owner[:-1]  # a segment joins consecutive vertices of the same line
        seg_start, seg_end, seg_line = coords[:-1][same], coords[1:][same], owner[:-1][same]
        length = np.hypot(*(seg_end - seg_start).T)
        keep = length > 0
        seg_start, seg_end, seg_line, length = seg_start[keep], seg_end[keep], seg_line[keep], length[keep]
        if len(seg_start) == 0:
            return cls._empty(len(arrays))
        if max_piece_m is None:
            n_pieces = np.ones(len(seg_start), dtype=np.int64)
        else:
            n_pieces = np.maximum(1, np.ceil(length / max_piece_m).astype(np.int64))
        # piece k of a segment cut in n spans the fractions [k/n, (k+1)/n] of it
        seg_of_piece = np.repeat(np.arange(len(seg_start)), n_pieces)
        first_piece = np.cumsum(n_pieces) - n_pieces
        k = np.arange(len(seg_of_piece)) - first_piece[seg_of_piece]
        n = n_pieces[seg_of_piece]
        t0, t1 = (k / n)[:, None], ((k + 1) / n)[:, None]
        a, b = seg_start[seg_of_piece], seg_end[seg_of_piece]
        starts, ends = a + (b - a) * t0, a + (b - a) * t1
        last = k == n - 1
        ends[last] = b[last]  # exact vertex at the end of each segment
        delta = seg_end - seg_start
        heading = np.degrees(np.arctan2(delta[:, 1], delta[:, 0])) % 360.0
        line = seg_line[seg_of_piece]
        tree = shapely.STRtree(shapely.linestrings(np.stack((starts, ends), axis=1)))
        both = np.concatenate((starts, ends))
        bounds = (*both.min(axis=0).tolist(), *both.max(axis=0).tolist())
        return cls(starts, ends, line, labels[line], heading[seg_of_piece], len(arrays), tree, bounds)

    @classmethod
    def _empty(cls, n_lines: int) -> SegmentIndex:
        empty2 = np.zeros((0, 2))
        empty = np.zeros(0, dtype=np.int64)
        return cls(empty2, empty2, empty, empty, np.zeros(0), n_lines, None)

    def __len__(self) -> int:
        return len(self.starts)

    def query(self, boxes: np.ndarray, predicate: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pieces meeting each box (N, 4) = (xmin, ymin, xmax, ymax): (box index, piece index) arrays,
        sorted by box index. Without ``predicate`` a piece's bounding box need only meet the box; one
        STRtree query serves the whole batch."""
        if self.tree is None or len(boxes) == 0:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        boxes = np.asarray(boxes, dtype=np.float64)
        pairs = self.tree.query(shapely.box(boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]), predicate=predicate)
        return pairs[0].astype(np.int64), pairs[1].astype(np.int64)

    def query_geometries(self, geometries: Any, predicate: str | None = "intersects") -> tuple[np.ndarray, np.ndarray]:
        """(geometry index, piece index) pairs of pieces meeting each shapely geometry (e.g. cut lines)."""
        if self.tree is None or len(geometries) == 0:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        pairs = self.tree.query(geometries, predicate=predicate)
        return pairs[0].astype(np.int64), pairs[1].astype(np.int64)

    def nearest(self, xy: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For (N, 2) points: the nearest point on any piece (N, 2), its distance (N,) and the piece (N,).

        The STRtree finds the nearest piece; the foot point on it is solved in closed form. With no
        pieces: NaN points, infinite distances, piece -1.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0 or self.tree is None:
            return np.full((len(xy), 2), np.nan), np.full(len(xy), np.inf), np.full(len(xy), -1, dtype=np.int64)
        pairs = self.tree.query_nearest(shapely.points(xy), all_matches=False)
        piece = np.empty(len(xy), dtype=np.int64)
        piece[pairs[0]] = pairs[1]
        a = self.starts[piece]
        e = self.ends[piece] - a
        ee = (e * e).sum(axis=1)
        t = np.clip(((xy - a) * e).sum(axis=1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        foot = a + t[:, None] * e
        return foot, np.hypot(*(xy - foot).T), piece

    def distance(self, xy: Any) -> np.ndarray:
        """Distance (metres) from each (N, 2) point to the nearest line."""
        return self.nearest(xy)[1]
