"""Per-class IoU, mIoU and IoU by forward-distance band (HDMapNet/P-MapNet style), over a dataset.

Intersections and unions are summed over all samples and only then divided (HDMapNet's
``total_intersect / total_union``), so large and small samples weigh by their pixel counts, not
equally. A class whose union is empty over the whole dataset (nothing predicted, nothing in the ground
truth) has IoU NaN and is left out of the mIoU; mIoU is NaN when every class is.

IoU by band measures the far-seeing view: the canvas columns are split by the absolute forward distance
|x_ego| (metres) of their pixel centres (:meth:`sdprior.grid.EgoGrid.column_x`) into bands ``[lo, hi)``
(default :data:`~sdprior.metrics.defaults.DEFAULT_BANDS_M`: 0-30, 30-60, 60-90, 90-120 m).
Bands are truncated to the canvas (a 120 m long patch reaches |x| = 60 m): a band that only partly
lies on the canvas is labelled by its covered part (e.g. ``"30-50"`` on a 100 m patch), a band with no
column on the canvas is omitted. Columns outside every band are ignored.

Prediction → mask rule: see :mod:`sdprior.metrics.inputs`. Accumulators over disjoint sample sets
(e.g. the ranks of a distributed run) combine with :meth:`IoUAccumulator.merge`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .. import settings
from ..classes import CLASSES, N_CLASSES
from ..errors import ConfigError, ShapeMismatchError
from ..grid import EgoGrid
from .defaults import DEFAULT_BANDS_M, DEFAULT_SCORE_THRESHOLD
from .inputs import Raster, as_batch, check_pair, check_range, finite_float, gt_masks, pred_masks, raster_grid
from .merging import check_mergeable


def _nan_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    num = np.asarray(num, dtype=np.float64)
    den = np.asarray(den, dtype=np.float64)
    out = np.full(np.broadcast(num, den).shape, np.nan)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _nanmean(values: np.ndarray) -> float:
    values = np.asarray(values, dtype=np.float64)
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else float("nan")


def intersections_unions_by_column(
    pred: Raster,
    gt: Raster,
    threshold: float = DEFAULT_SCORE_THRESHOLD,
    num_classes: int = N_CLASSES,
    first_sample: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel intersection and union counts per class and column, summed over samples and rows.

    Returns two int64 arrays (num_classes, W). Values are checked (:mod:`sdprior.metrics.inputs`);
    ``first_sample`` is the index of the batch's first sample in messages.
    """
    p = as_batch(pred, "prediction")
    g = as_batch(gt, "ground truth")
    check_pair(p, g, num_classes)
    pm = pred_masks(p, num_classes, threshold, first_sample)
    gm = gt_masks(g, first_sample)
    inter = np.logical_and(pm, gm).sum(axis=(0, 2), dtype=np.int64)
    union = np.logical_or(pm, gm).sum(axis=(0, 2), dtype=np.int64)
    return inter, union


def iou_per_class(
    pred: Raster, gt: Raster, threshold: float = DEFAULT_SCORE_THRESHOLD, num_classes: int = N_CLASSES
) -> np.ndarray:
    """IoU per class (float64, NaN where the union is empty) of ``pred`` vs ``gt`` (N, C, H, W), pooled."""
    inter, union = intersections_unions_by_column(pred, gt, threshold, num_classes)
    return _nan_div(inter.sum(axis=1), union.sum(axis=1))


def parse_bands(edges: Sequence[float]) -> list[tuple[float, float]]:
    """Consecutive band edges (metres of |x_ego|, increasing, >= 0) → [(lo, hi), ...].

    Raises :class:`~sdprior.errors.ConfigError` naming ``bands_m``.
    """
    try:
        values = [float(v) for v in edges]
    except (TypeError, ValueError):
        raise ConfigError(f"bands_m: band edges must be numbers (metres); got {edges!r}") from None
    if (
        len(values) < 2
        or not all(np.isfinite(values))
        or values[0] < 0
        or any(b <= a for a, b in zip(values, values[1:]))
    ):
        raise ConfigError(f"bands_m: band edges must be at least two increasing distances >= 0 (metres); got {edges!r}")
    return list(zip(values[:-1], values[1:]))


def band_columns(grid: EgoGrid, bands: Sequence[tuple[float, float]]) -> dict[str, np.ndarray]:
    """Label → boolean column selector of each band that has columns on the grid (truncated labels)."""
    ax = np.abs(grid.column_x())
    reach = grid.range_x / 2
    out: dict[str, np.ndarray] = {}
    for lo, hi in bands:
        cols = (ax >= lo) & (ax < hi)
        if not cols.any():
            continue
        out[f"{lo:g}-{min(hi, reach):g}"] = cols
    return out


@dataclass
class IoUResult:
    """Pooled IoU: per class, mean, and per forward-distance band (label → per class + mean)."""

    classes: tuple[str, ...]
    iou: np.ndarray
    intersection: np.ndarray
    union: np.ndarray
    band_iou: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def miou(self) -> float:
        """Mean IoU over classes with a non-empty union (NaN if none)."""
        return _nanmean(self.iou)

    def band_miou(self, label: str) -> float:
        """Mean IoU of one band (NaN if every class of it is)."""
        return _nanmean(self.band_iou[label])

    def to_dict(self) -> dict[str, object]:
        """JSON-ready: ``iou`` (class → value), ``miou``, ``iou_by_band`` (label → class → value + ``mean``).

        NaN stays NaN here (:meth:`sdprior.metrics.Evaluator.result` writes it as None).
        """
        return {
            "iou": {c: float(v) for c, v in zip(self.classes, self.iou)},
            "miou": self.miou,
            "iou_by_band": {
                label: {**{c: float(v) for c, v in zip(self.classes, values)}, "mean": _nanmean(values)}
                for label, values in self.band_iou.items()
            },
        }


class IoUAccumulator:
    """Accumulates per-class, per-column intersections and unions over batches; ``compute()`` divides.

    ``range_m`` (X forward, Y lateral metres) and ``resolution`` (m/px, None = X / W) place the columns
    for the distance bands; ``bands_m`` are band edges in metres of |x_ego| (None: no bands);
    ``threshold`` binarises C-channel float predictions. Picklable; :meth:`merge` adds another
    accumulator's counts (its samples must be disjoint from this one's).
    """

    def __init__(
        self,
        range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
        resolution: float | None = None,
        *,
        bands_m: Sequence[float] | None = DEFAULT_BANDS_M,
        threshold: float = DEFAULT_SCORE_THRESHOLD,
        classes: Sequence[str] = CLASSES,
    ) -> None:
        self.range_m, self.resolution = check_range(range_m, resolution)
        self.bands = parse_bands(bands_m) if bands_m is not None else []
        self.threshold = finite_float("threshold", threshold)
        self.classes = tuple(classes)
        self.reset()

    def reset(self) -> None:
        """Forget every batch added so far."""
        self._inter: np.ndarray | None = None
        self._union: np.ndarray | None = None
        self._grid: EgoGrid | None = None
        self.samples = 0

    @property
    def grid(self) -> EgoGrid | None:
        """The ego grid of the rasters added so far (None before the first batch)."""
        return self._grid

    def _config(self) -> tuple[object, ...]:
        return self.range_m, self.resolution, self.bands, self.threshold, self.classes

    def update(self, pred: Raster, gt: Raster) -> None:
        """Add a batch: ``pred`` (N, C or C+1, H, W), ``gt`` (N, C, H, W); numpy arrays or tensors."""
        p = as_batch(pred, "prediction")
        g = as_batch(gt, "ground truth")
        check_pair(p, g, len(self.classes))
        grid = raster_grid(g.shape[2:], self.range_m, self.resolution)
        self._check_grid(grid)
        inter, union = intersections_unions_by_column(p, g, self.threshold, len(self.classes), self.samples)
        self._add(grid, inter, union, p.shape[0])

    def _check_grid(self, grid: EgoGrid) -> None:
        if self._grid is not None and grid.shape != self._grid.shape:
            raise _canvas_changed(self._grid.shape, grid.shape)

    def _add(self, grid: EgoGrid, inter: np.ndarray, union: np.ndarray, samples: int) -> None:
        if self._inter is None or self._union is None:
            self._grid, self._inter, self._union = grid, inter.copy(), union.copy()
        else:
            self._inter += inter
            self._union += union
        self.samples += samples

    def merge(self, other: IoUAccumulator) -> IoUAccumulator:
        """Add ``other``'s counts (samples disjoint from this one's): the figures are then those of one
        accumulator over both sample sets. ``other`` must have the same configuration
        (:class:`~sdprior.errors.ConfigError` otherwise) and grid. Returns ``self``."""
        check_mergeable(
            self,
            other,
            "IoU accumulators of different configurations",
            "range_m, resolution, bands_m, threshold, classes",
        )
        if other._grid is None or other._inter is None or other._union is None:
            return self
        self._check_grid(other._grid)
        self._add(other._grid, other._inter, other._union, other.samples)
        return self

    def compute(self) -> IoUResult:
        """Pooled IoU so far (all NaN before any update)."""
        n = len(self.classes)
        if self._inter is None or self._union is None or self._grid is None:
            return IoUResult(self.classes, np.full(n, np.nan), np.zeros(n, np.int64), np.zeros(n, np.int64))
        inter = self._inter.sum(axis=1)
        union = self._union.sum(axis=1)
        bands = {
            label: _nan_div(self._inter[:, cols].sum(axis=1), self._union[:, cols].sum(axis=1))
            for label, cols in band_columns(self._grid, self.bands).items()
        }
        return IoUResult(self.classes, _nan_div(inter, union), inter, union, bands)


def _canvas_changed(before: tuple[int, int], now: tuple[int, int]) -> Exception:
    return ShapeMismatchError(f"canvas size changed between batches: {before[0]}x{before[1]} then {now[0]}x{now[1]} px")
