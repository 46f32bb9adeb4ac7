"""What both protocols read: the prediction and ground-truth vector frames as flat arrays over one list of
samples (GT's), and the vectorised polyline helpers they share (clipping, interpolation along lines).

Frames are GT's samples, in GT's order (:func:`sdprior.vectors.schema.sample_order`); a GT sample without
PRED rows has no prediction; PRED sample ids that GT lacks are an error. Rows keep their file order inside
a sample (P-MapNet's instance ids and overwrites depend on it).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from ...classes import CLASSES
from ...errors import InputFileError
from ...vectors.schema import CLASS, GEOMETRY, SAMPLE_ID, SCORE, check_vectors, sample_order

_LINE_TYPES = (1, 2)  # LineString, LinearRing


class VectorEvalWarning(UserWarning):
    """Something a user should know about an evaluation (e.g. samples of GT without any prediction)."""


@dataclass(frozen=True)
class Lines:
    """Polylines as one flat array: ``coords`` (P, 2) float64 metres, line ``k`` is
    ``coords[starts[k] : starts[k] + counts[k]]``; per line its ``frame`` (index into the sample list),
    ``label`` (class index), ``score`` (NaN for ground truth) and ``row`` (the file row it came from)."""

    coords: np.ndarray
    starts: np.ndarray
    counts: np.ndarray
    frame: np.ndarray
    label: np.ndarray
    score: np.ndarray
    row: np.ndarray

    def __len__(self) -> int:
        return len(self.counts)

    def line(self, k: int) -> np.ndarray:
        return self.coords[self.starts[k] : self.starts[k] + self.counts[k]]

    def lengths(self) -> np.ndarray:
        """(L,) length of each line, metres."""
        seg = np.hypot(*np.diff(self.coords, axis=0).T)
        own = np.ones(len(seg), dtype=bool)
        ends = self.starts + self.counts - 1
        own[ends[ends < len(seg)]] = False  # a segment from a line's last point to the next line's first
        cum = np.concatenate(([0.0], np.cumsum(np.where(own, seg, 0.0))))
        return cum[ends] - cum[self.starts]

    def select(self, mask: np.ndarray) -> Lines:
        """The lines where ``mask`` (bool) or at the indices ``mask`` (int), in that order."""
        idx = np.flatnonzero(mask) if np.asarray(mask).dtype == bool else np.asarray(mask, dtype=np.int64)
        counts = self.counts[idx]
        starts = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64) if len(idx) else counts
        # every point of the chosen lines, one gather
        offsets = np.arange(int(counts.sum())) - np.repeat(starts, counts)
        coords = self.coords[np.repeat(self.starts[idx], counts) + offsets]
        return Lines(coords, starts, counts, self.frame[idx], self.label[idx], self.score[idx], self.row[idx])

    def geoms(self) -> np.ndarray:
        """The lines as shapely LineStrings (one vectorised call)."""
        if not len(self):
            return np.empty(0, dtype=object)
        return np.asarray(
            shapely.linestrings(self.coords, indices=np.repeat(np.arange(len(self)), self.counts)), dtype=object
        )


def lines_from_arrays(arrays: Sequence[np.ndarray], frame: Any, label: Any, score: Any, row: Any) -> Lines:
    counts = np.asarray([len(a) for a in arrays], dtype=np.int64)
    coords = np.concatenate(arrays).astype(np.float64) if len(arrays) else np.zeros((0, 2))
    starts = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64) if len(arrays) else counts
    return Lines(
        coords,
        starts,
        counts,
        np.asarray(frame, dtype=np.int64).reshape(-1),
        np.asarray(label, dtype=np.int64).reshape(-1),
        np.asarray(score, dtype=np.float64).reshape(-1),
        np.asarray(row, dtype=np.int64).reshape(-1),
    )


def lines_from_geoms(geoms: np.ndarray, frame: Any, label: Any, score: Any, row: Any) -> Lines:
    """:class:`Lines` of shapely LineStrings (vectorised coordinate extraction)."""
    coords, index = shapely.get_coordinates(geoms, return_index=True)
    counts = np.bincount(index, minlength=len(geoms)).astype(np.int64)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64)
    return Lines(
        coords.astype(np.float64),
        starts,
        counts,
        np.asarray(frame, dtype=np.int64),
        np.asarray(label, dtype=np.int64),
        np.asarray(score, dtype=np.float64),
        np.asarray(row, dtype=np.int64),
    )


@dataclass(frozen=True)
class EvalInputs:
    """PRED and GT of one evaluation over ``sample_ids`` (GT's samples, in order)."""

    sample_ids: list[str]
    pred: Lines
    gt: Lines
    samples_without_prediction: int


def prepare(pred: Any, gt: Any) -> EvalInputs:
    """Check both frames and put them on GT's sample list (see the module docstring)."""
    check_vectors(pred, "pred")
    check_vectors(gt, "gt")
    samples = sample_order(gt)
    index = {s: i for i, s in enumerate(samples)}
    pred_samples = sample_order(pred)
    extra = [s for s in pred_samples if s not in index]
    if extra:
        raise InputFileError(
            f"{len(extra)} sample id(s) of PRED are not in GT (first {extra[0]!r}); PRED and GT must describe "
            "the same samples (GT may have more)"
        )
    with_pred = set(pred[SAMPLE_ID].tolist())
    missing = sum(1 for s in samples if s not in with_pred)
    if len(pred_samples) < len(samples):
        warnings.warn(
            f"PRED covers {len(pred_samples)} of GT's {len(samples)} samples; the others are scored as samples "
            "without any prediction",
            VectorEvalWarning,
            stacklevel=3,
        )
    return EvalInputs(samples, _lines(pred, index, scored=True), _lines(gt, index, scored=False), missing)


def _lines(frame: Any, index: dict[str, int], scored: bool) -> Lines:
    label_of = {name: i for i, name in enumerate(CLASSES)}
    frames = np.asarray([index[s] for s in frame[SAMPLE_ID].tolist()], dtype=np.int64)
    labels = np.asarray([label_of[c] for c in frame[CLASS].tolist()], dtype=np.int64)
    score = frame[SCORE].to_numpy(dtype=np.float64) if scored else np.full(len(frame), np.nan)
    geoms = np.asarray(frame[GEOMETRY].array, dtype=object)
    coords, idx = shapely.get_coordinates(geoms, return_index=True)
    counts = np.bincount(idx, minlength=len(geoms)).astype(np.int64)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64)
    return Lines(coords, starts, counts, frames, labels, score, np.arange(len(frame), dtype=np.int64))


def clip_parts(lines: Lines, box: tuple[float, float, float, float]) -> tuple[Lines, np.ndarray]:
    """Each line cut to ``box`` (``line.intersection(box)``, as MapTR and P-MapNet clip), one entry per
    LineString part (>= 2 points; points of the cut are dropped), in line order; and for each input line
    whether its cut is non-empty (P-MapNet appends a confidence for every non-empty cut, even a point)."""
    if not len(lines):
        return lines, np.zeros(0, dtype=bool)
    geoms = lines.geoms()
    area = shapely.box(*box)
    # a simple open line without repeated points whose vertices lie strictly inside the box, but for its ends,
    # which may lie on its border (as the lines of a GT file cut to the patch do), is its own cut: GEOS gives
    # back the same vertices in the same order (tested against the overlay); only the others go through it
    x, y = lines.coords[:, 0], lines.coords[:, 1]
    strict = (x > box[0]) & (x < box[2]) & (y > box[1]) & (y < box[3])
    closed = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    ends = lines.starts + lines.counts - 1
    is_end = np.zeros(len(x), dtype=bool)
    is_end[lines.starts] = True
    is_end[ends] = True
    inside = np.logical_and.reduceat(np.where(is_end, closed, strict), lines.starts)
    inside &= (lines.counts > 2) | strict[lines.starts] | strict[ends]  # not a chord along the border
    seg = np.diff(lines.coords, axis=0)
    zero = np.flatnonzero((seg == 0).all(axis=1))
    owner = np.searchsorted(lines.starts, zero, side="right") - 1
    inside[owner[zero + 1 <= ends[owner]]] = False  # a repeated point
    inside[inside] = ~shapely.is_closed(geoms[inside])
    inside[inside] = shapely.is_simple(geoms[inside])
    own = np.flatnonzero(inside)
    rows = np.flatnonzero(~inside)
    cut = shapely.intersection(geoms[rows], area)
    non_empty = np.ones(len(lines), dtype=bool)
    non_empty[rows] = ~shapely.is_empty(cut)
    parts, owner = shapely.get_parts(cut, return_index=True)
    parts, inner = shapely.get_parts(parts, return_index=True)  # a collection of lines and points
    owner = rows[owner[inner]]
    keep = np.isin(shapely.get_type_id(parts), _LINE_TYPES) & ~shapely.is_empty(parts)
    parts, owner = parts[keep], owner[keep]
    out = lines.select(own)
    if len(parts):  # the parts of the cut lines put in line order among the others (parts of a line in order)
        cut_parts = lines_from_geoms(
            parts, lines.frame[owner], lines.label[owner], lines.score[owner], lines.row[owner]
        )
        out = _concat(out, cut_parts).select(np.argsort(np.concatenate((own, owner)), kind="stable"))
    two = out.counts >= 2
    return (out if two.all() else out.select(two)), non_empty


def _concat(a: Lines, b: Lines) -> Lines:
    """The lines of ``a``, then those of ``b``."""
    return Lines(
        np.concatenate((a.coords, b.coords)),
        np.concatenate((a.starts, b.starts + len(a.coords))),
        *(np.concatenate((getattr(a, f), getattr(b, f))) for f in ("counts", "frame", "label", "score", "row")),
    )


def interpolate(lines: Lines, distances: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """Points at ``distances`` (metres from the start) along line ``owner[k]``, vectorised for all lines.

    What shapely's ``line.interpolate(d)`` gives for ``0 <= d <= length`` (linear along the segment the
    distance falls in; zero-length segments are passed over), clamped to the ends outside that range.
    """
    if not len(distances):
        return np.zeros((0, 2))
    coords = lines.coords
    seg = np.diff(coords, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    last = lines.starts + lines.counts - 1
    own = np.ones(len(seg_len), dtype=bool)
    own[last[last < len(seg_len)]] = False
    # a trailing 0: the length of the "segment" at the very last point (a one-point line), as any foreign one
    seg_len = np.append(np.where(own, seg_len, 0.0), 0.0)
    cum = np.concatenate(([0.0], np.cumsum(seg_len[:-1])))  # global arc length at each vertex
    start_arc = cum[lines.starts]
    local_cum = cum - np.repeat(start_arc, lines.counts)  # arc length from the own line's start
    # per vertex: the step to the line's next vertex (none from its last)
    nxt = np.minimum(np.arange(1, len(coords) + 1), np.repeat(last, lines.counts))
    step = coords[nxt] - coords
    target = start_arc[owner] + np.clip(distances, 0.0, None)
    # the segment a distance falls in: the last vertex of the line at or before it (not the line's last one)
    vertex = np.searchsorted(cum, target, side="right") - 1
    top = np.maximum(last - 1, lines.starts)
    vertex = np.clip(vertex, lines.starts[owner], top[owner])
    base = local_cum[vertex]
    length = seg_len[vertex]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(length > 0, (distances - base) / np.where(length > 0, length, 1.0), 0.0)
    frac = np.clip(frac, 0.0, 1.0)
    return coords[vertex] + frac[:, None] * step[vertex]
