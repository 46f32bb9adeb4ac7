"""Map realism without learned weights: skeleton-length ratio and fragments per 100 m, by forward band.

The paper rates realism with LPIPS, which needs ImageNet weights; these two measures need none and
read what a refined map should fix: broken lines (fragments) and doubled or wavy ones (too much line).
Both are computed per class (divider, ped_crossing, boundary; divider is the headline) over the whole
canvas (``"all"``) and per forward-distance band, and pooled over the dataset: the counts are summed
over samples and divided only at the end (as the IoU).

Definitions (units: metres, ego frame of :class:`sdprior.grid.EgoGrid`; x forward):

* **Skeleton.** A class mask (prediction → mask rule of :mod:`sdprior.metrics.inputs`, as for the IoU;
  instance ids count as masks, non-zero) is thinned and traced into pixel polylines by
  :mod:`sdprior.metrics.vectorize` (same thinning, spur pruning ``spur_px`` and ``min_pixels`` as
  the AP). Only the pixels of the traced polylines make the skeleton (pruned spurs and dropped short
  pieces do not count).
* **Band.** A pixel belongs to a band when the |x_ego| of its column centre lies in ``[lo, hi)`` (the
  columns of :func:`sdprior.metrics.iou.band_columns`, so the bands, their labels, e.g. ``"0-30"``,
  and their truncation to the canvas are those of ``iou_by_band``).
* **Skeleton length** of a class in a band: the summed length of the polylines' pixel steps
  (``resolution`` metres for a 4-neighbour step, ``sqrt(2) * resolution`` for a diagonal one), each
  step split half to the band of each of its two pixels (a step across a band edge counts half on each
  side; the bands' lengths add up to the whole line's). An 8-connected pixel path overestimates the
  length of an oblique straight line (by up to about 8 % at 22.5°); prediction and ground truth share
  the bias, so the ratio hardly sees it.
* **Skeleton-length ratio** = Σ predicted length / Σ GT length (sums over the dataset). 1.0 for a
  perfect prediction; below 1 for missing or broken lines, above 1 for doubled, wavy or spurious ones;
  0 for an empty prediction; NaN (None in JSON) where the GT has no length.
* **Pieces** of a class in a band: the 8-connected components of the skeleton pixels that lie in the
  band (columns of other bands removed): a line that leaves the band and comes back counts twice, a
  fork or junction does not split a piece, a line crossing a band edge counts once in each band.
* **Fragments per 100 m** = Σ pieces / (Σ GT length / 100 m), for the prediction (``pred``) and for
  the ground truth itself (``gt``, the reference: a perfect prediction matches it, not 0). Both are
  divided by the GT length, so a prediction whose lines are broken into k pieces each scores k times
  the GT's rate.

Counts are kept as integers (half-steps of each kind, pieces), so merging accumulators of disjoint
sample sets (:meth:`RealismAccumulator.merge`, e.g. the ranks of a distributed run) gives exactly the
figures of one pass. OpenCV is imported on first use; torch never (tensors are duck-typed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .. import settings
from ..classes import CLASSES
from ..errors import ShapeMismatchError
from ..grid import EgoGrid, non_negative_int, positive_int
from .defaults import DEFAULT_BANDS_M, DEFAULT_MIN_PIXELS, DEFAULT_SCORE_THRESHOLD, DEFAULT_SPUR_PX
from .inputs import Raster, as_batch, check_pair, check_range, finite_float, gt_masks, pred_masks, raster_grid
from .iou import band_columns, parse_bands
from .merging import check_mergeable
from .vectorize import mask_to_pixel_paths

#: Label of the whole-canvas entry (every column, also those outside the bands).
ALL = "all"
#: Metric keys of each level of :meth:`RealismResult.to_dict` (each maps class → value).
KEYS = (
    "length_ratio",
    "fragments_per_100m",
    "gt_fragments_per_100m",
    "pred_length_m",
    "gt_length_m",
    "pred_pieces",
    "gt_pieces",
)


def _ratio(num: np.ndarray, den: np.ndarray, scale: float = 1.0) -> np.ndarray:
    out = np.full(np.broadcast(num, den).shape, np.nan)
    np.divide(scale * np.asarray(num, np.float64), den, out=out, where=np.asarray(den) > 0)
    return out


def level_columns(grid: EgoGrid, bands: Sequence[tuple[float, float]]) -> tuple[tuple[str, ...], np.ndarray]:
    """Labels (``"all"``, then the bands on the canvas) and their (L, W) bool column selectors."""
    selectors = band_columns(grid, bands)
    labels = (ALL, *selectors)
    return labels, np.stack([np.ones(grid.width, bool), *selectors.values()])


def skeleton_counts(
    mask: np.ndarray,
    columns: np.ndarray,
    spur_px: int = DEFAULT_SPUR_PX,
    min_pixels: int = DEFAULT_MIN_PIXELS,
) -> np.ndarray:
    """(3, L) int64 counts of one 2-D binary mask per level (rows of the (L, W) bool ``columns``):
    4-neighbour half-steps, diagonal half-steps and pieces of its traced skeleton (module docstring)."""
    import cv2

    n_levels, width = columns.shape
    out = np.zeros((3, n_levels), np.int64)
    paths = mask_to_pixel_paths(mask, spur_px, min_pixels)
    if not paths:
        return out
    pixels = np.concatenate(paths)
    steps = np.concatenate([np.abs(np.diff(p, axis=0)) for p in paths])
    ends = np.concatenate([np.stack([p[:-1, 1], p[1:, 1]], axis=1) for p in paths])  # (S, 2) columns
    diagonal = (steps[:, 0] != 0) & (steps[:, 1] != 0)
    sel = columns.astype(np.int64)
    for k, which in enumerate((~diagonal, diagonal)):
        per_column = np.bincount(ends[which].ravel(), minlength=width)
        out[k] = sel @ per_column
    # pieces: 8-connected components of the skeleton pixels in each level's columns (bounding-box crop)
    r0, c0 = pixels.min(axis=0)
    r1, c1 = pixels.max(axis=0) + 1
    img = np.zeros((r1 - r0, c1 - c0), np.uint8)
    img[pixels[:, 0] - r0, pixels[:, 1] - c0] = 1
    present = np.bincount(pixels[:, 1], minlength=width) > 0
    for level in range(n_levels):
        cols = columns[level]
        if not (present & cols).any():
            continue
        part = img if cols[c0:c1].all() else img * cols[c0:c1].astype(np.uint8)[None, :]
        out[2, level] = cv2.connectedComponents(part, connectivity=8)[0] - 1
    return out


@dataclass
class RealismResult:
    """Pooled skeleton lengths (metres) and pieces, (C, L) per class and level (``"all"`` + bands)."""

    classes: tuple[str, ...]
    levels: tuple[str, ...]
    pred_length_m: np.ndarray
    gt_length_m: np.ndarray
    pred_pieces: np.ndarray
    gt_pieces: np.ndarray
    samples: int = 0

    @property
    def length_ratio(self) -> np.ndarray:
        """(C, L) predicted / GT skeleton length (NaN where the GT has none)."""
        return _ratio(self.pred_length_m, self.gt_length_m)

    @property
    def fragments_per_100m(self) -> np.ndarray:
        """(C, L) predicted pieces per 100 m of GT skeleton (NaN where the GT has none)."""
        return _ratio(self.pred_pieces, self.gt_length_m, 100.0)

    @property
    def gt_fragments_per_100m(self) -> np.ndarray:
        """(C, L) GT pieces per 100 m of GT skeleton: the reference value of :attr:`fragments_per_100m`."""
        return _ratio(self.gt_pieces, self.gt_length_m, 100.0)

    def level(self, label: str) -> dict[str, dict[str, float]]:
        """Metric key (:data:`KEYS`) → class → value of one level (``"all"`` or a band label)."""
        j = self.levels.index(label)
        values = {
            "length_ratio": self.length_ratio,
            "fragments_per_100m": self.fragments_per_100m,
            "gt_fragments_per_100m": self.gt_fragments_per_100m,
            "pred_length_m": self.pred_length_m,
            "gt_length_m": self.gt_length_m,
            "pred_pieces": self.pred_pieces,
            "gt_pieces": self.gt_pieces,
        }
        return {
            key: {c: (int(v) if key.endswith("pieces") else float(v)) for c, v in zip(self.classes, arr[:, j])}
            for key, arr in values.items()
        }

    def to_dict(self) -> dict[str, object]:
        """JSON-ready: the :data:`KEYS` of the whole canvas (class → value) and ``by_band`` (band label →
        the same keys). NaN stays NaN here (:meth:`sdprior.metrics.Evaluator.result` writes None)."""
        return {**self.level(ALL), "by_band": {label: self.level(label) for label in self.levels[1:]}}


class RealismAccumulator:
    """Accumulates skeleton lengths and pieces of predicted and GT class masks over batches.

    ``range_m`` (X forward, Y lateral metres) and ``resolution`` (m/px, None = X / W) place the raster;
    ``bands_m``: band edges in metres of |x_ego| (None: only ``"all"``); ``threshold`` binarises
    C-channel float predictions; ``spur_px`` / ``min_pixels``: the tracing's spur pruning and shortest
    polyline (:func:`sdprior.metrics.vectorize.trace_skeleton`). Bad values raise
    :class:`~sdprior.errors.ConfigError` naming the parameter. Picklable; :meth:`merge` adds another
    accumulator's counts. Definitions: module docstring.
    """

    def __init__(
        self,
        range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
        resolution: float | None = None,
        *,
        bands_m: Sequence[float] | None = DEFAULT_BANDS_M,
        threshold: float = DEFAULT_SCORE_THRESHOLD,
        classes: Sequence[str] = CLASSES,
        spur_px: int = DEFAULT_SPUR_PX,
        min_pixels: int = DEFAULT_MIN_PIXELS,
    ) -> None:
        self.range_m, self.resolution = check_range(range_m, resolution)
        self.bands = parse_bands(bands_m) if bands_m is not None else []
        self.threshold = finite_float("threshold", threshold)
        self.classes = tuple(classes)
        self.spur_px = non_negative_int("spur_px", spur_px)
        self.min_pixels = positive_int("min_pixels", min_pixels)
        self.reset()

    def reset(self) -> None:
        """Forget every batch added so far."""
        self._grid: EgoGrid | None = None
        self._levels: tuple[str, ...] = ()
        self._columns: np.ndarray | None = None
        # (side: pred, gt) x (4-neighbour half-steps, diagonal half-steps, pieces) x class x level
        self._counts: np.ndarray | None = None
        self.samples = 0

    @property
    def grid(self) -> EgoGrid | None:
        """The ego grid of the rasters added so far (None before the first batch)."""
        return self._grid

    def _config(self) -> tuple[object, ...]:
        return self.range_m, self.resolution, self.bands, self.threshold, self.classes, self.spur_px, self.min_pixels

    def _set_grid(self, grid: EgoGrid) -> None:
        if self._grid is None:
            self._grid = grid
            self._levels, self._columns = level_columns(grid, self.bands)
            self._counts = np.zeros((2, 3, len(self.classes), len(self._levels)), np.int64)
        elif grid.shape != self._grid.shape:
            raise ShapeMismatchError(
                f"canvas size changed between batches: {self._grid.height}x{self._grid.width} "
                f"then {grid.height}x{grid.width} px"
            )

    def update(self, pred: Raster, gt: Raster) -> None:
        """Add a batch: ``pred`` (N, C or C+1, H, W), ``gt`` (N, C, H, W); numpy arrays or tensors."""
        p = as_batch(pred, "prediction")
        g = as_batch(gt, "ground truth")
        check_pair(p, g, len(self.classes))
        self._set_grid(raster_grid(g.shape[2:], self.range_m, self.resolution))
        assert self._counts is not None and self._columns is not None
        n = len(self.classes)
        masks = (pred_masks(p, n, self.threshold, self.samples), gt_masks(g, self.samples))
        for side, m in enumerate(masks):
            for i in range(m.shape[0]):
                for c in range(n):
                    if m[i, c].any():
                        self._counts[side, :, c] += skeleton_counts(
                            m[i, c], self._columns, self.spur_px, self.min_pixels
                        )
        self.samples += p.shape[0]

    def merge(self, other: RealismAccumulator) -> RealismAccumulator:
        """Add ``other``'s counts (samples disjoint from this one's): the figures are then exactly those of
        one accumulator over both sample sets. ``other`` must have the same configuration
        (:class:`~sdprior.errors.ConfigError` otherwise) and canvas. Returns ``self``."""
        check_mergeable(
            self,
            other,
            "realism accumulators of different configurations",
            "range_m, resolution, bands_m, threshold, classes, spur_px, min_pixels",
        )
        if other._grid is None or other._counts is None:
            return self
        self._set_grid(other._grid)
        assert self._counts is not None
        self._counts += other._counts
        self.samples += other.samples
        return self

    def compute(self) -> RealismResult:
        """Pooled lengths and pieces so far (before any update: only ``"all"``, zero lengths, NaN ratios)."""
        n = len(self.classes)
        if self._counts is None or self._grid is None:
            zero = np.zeros((n, 1))
            return RealismResult(self.classes, (ALL,), zero, zero, zero.astype(np.int64), zero.astype(np.int64))
        half = 0.5 * self._grid.resolution
        length = half * (self._counts[:, 0] + math.sqrt(2.0) * self._counts[:, 1])
        pieces = self._counts[:, 2]
        return RealismResult(
            self.classes, self._levels, length[0], length[1], pieces[0].copy(), pieces[1].copy(), self.samples
        )
