"""Per-class IoU, mIoU and IoU by forward-distance band (HDMapNet/P-MapNet style), over a dataset.

Intersections and unions are summed over all samples and only then divided (HDMapNet's
``total_intersect / total_union``), so large and small samples weigh by their pixel counts, not
equally. A class whose union is empty over the whole dataset (nothing predicted, nothing in the ground
truth) has IoU NaN and is left out of the mIoU; mIoU is NaN when every class is.

IoU by band measures the far-seeing view: the canvas columns are split by the absolute forward distance
|x_ego| (metres) of their pixel centres into bands ``[lo, hi)`` (default 0-30, 30-60, 60-90, 90-120 m).
Bands are truncated to the canvas (a 120 m long patch reaches |x| = 60 m): a band that only partly
lies on the canvas is labelled by its covered part (e.g. ``"30-50"`` on a 100 m patch), a band with no
column on the canvas is omitted. Columns outside every band are ignored.

Prediction → mask rule: see :mod:`sdprior.metrics.inputs`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ShapeMismatchError
from .inputs import CLASSES, Canvas, MetricConfigError, as_batch, check_pair, gt_masks, pred_masks

#: Default forward-distance band edges, metres of |x_ego|.
DEFAULT_BANDS_M: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 120.0)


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
    pred: Any, gt: Any, threshold: float = 0.5, num_classes: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel intersection and union counts per class and column, summed over samples and rows.

    Returns two int64 arrays (num_classes, W).
    """
    p = as_batch(pred, "prediction")
    g = as_batch(gt, "ground truth")
    check_pair(p, g, num_classes)
    pm = pred_masks(p, num_classes, threshold)
    gm = gt_masks(g)
    inter = np.logical_and(pm, gm).sum(axis=(0, 2), dtype=np.int64)
    union = np.logical_or(pm, gm).sum(axis=(0, 2), dtype=np.int64)
    return inter, union


def iou_per_class(pred: Any, gt: Any, threshold: float = 0.5, num_classes: int = 3) -> np.ndarray:
    """IoU per class (float64, NaN where the union is empty) of ``pred`` vs ``gt`` (N, C, H, W), pooled."""
    inter, union = intersections_unions_by_column(pred, gt, threshold, num_classes)
    return _nan_div(inter.sum(axis=1), union.sum(axis=1))


def parse_bands(edges: Sequence[float]) -> list[tuple[float, float]]:
    """Consecutive band edges (metres of |x_ego|, increasing, >= 0) → [(lo, hi), ...]."""
    try:
        values = [float(v) for v in edges]
    except (TypeError, ValueError):
        raise MetricConfigError(f"band edges must be numbers (metres); got {edges!r}") from None
    if len(values) < 2 or values[0] < 0 or any(b <= a for a, b in zip(values, values[1:])):
        raise MetricConfigError(f"band edges must be at least two increasing distances >= 0 (metres); got {edges!r}")
    return list(zip(values[:-1], values[1:]))


def band_columns(
    canvas: Canvas, bands: Sequence[tuple[float, float]], width: int | None = None
) -> dict[str, np.ndarray]:
    """Label → boolean column selector of each band that has columns on the canvas (truncated labels)."""
    ax = np.abs(canvas.column_x(width))
    reach = canvas.range_x / 2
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
        return _nanmean(self.band_iou[label])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``iou`` (class → value), ``miou``, ``iou_by_band`` (label → class → value + ``mean``).

        NaN stays NaN here; the CLI writes it as null.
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
    for the distance bands; ``bands`` are band edges in metres of |x_ego| (None: no bands).
    """

    def __init__(
        self,
        range_m: Sequence[float] = (120.0, 60.0),
        resolution: float | None = None,
        bands: Sequence[float] | None = DEFAULT_BANDS_M,
        threshold: float = 0.5,
        classes: Sequence[str] = CLASSES,
    ) -> None:
        self.range_m = tuple(float(v) for v in range_m)
        self.resolution = resolution
        self.bands = parse_bands(bands) if bands is not None else []
        self.threshold = float(threshold)
        self.classes = tuple(classes)
        self._inter: np.ndarray | None = None
        self._union: np.ndarray | None = None
        self._canvas: Canvas | None = None
        self.samples = 0

    def update(self, pred: Any, gt: Any) -> None:
        """Add a batch: ``pred`` (N, C or C+1, H, W), ``gt`` (N, C, H, W); numpy arrays or tensors."""
        p = as_batch(pred, "prediction")
        g = as_batch(gt, "ground truth")
        check_pair(p, g, len(self.classes))
        canvas = Canvas.make(self.range_m, self.resolution, g.shape[2:])
        if self._canvas is not None and canvas.shape != self._canvas.shape:
            raise _canvas_changed(self._canvas.shape, canvas.shape)
        inter, union = intersections_unions_by_column(p, g, self.threshold, len(self.classes))
        if self._inter is None:
            self._canvas, self._inter, self._union = canvas, inter, union
        else:
            self._inter += inter
            self._union += union
        self.samples += p.shape[0]

    def compute(self) -> IoUResult:
        """Pooled IoU so far (all NaN before any update)."""
        n = len(self.classes)
        if self._inter is None or self._canvas is None:
            return IoUResult(self.classes, np.full(n, np.nan), np.zeros(n, np.int64), np.zeros(n, np.int64))
        inter = self._inter.sum(axis=1)
        union = self._union.sum(axis=1)
        bands = {
            label: _nan_div(self._inter[:, cols].sum(axis=1), self._union[:, cols].sum(axis=1))
            for label, cols in band_columns(self._canvas, self.bands, self._inter.shape[1]).items()
        }
        return IoUResult(self.classes, _nan_div(inter, union), inter, union, bands)


def _canvas_changed(before: tuple[int, int], now: tuple[int, int]) -> Exception:
    return ShapeMismatchError(f"canvas size changed between batches: {before[0]}x{before[1]} then {now[0]}x{now[1]} px")
