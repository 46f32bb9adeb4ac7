"""Metric inputs: arrays or torch tensors in, binary masks / class scores / canvas geometry out.

Rasters are (N, C, H, W) (a single (C, H, W) sample is accepted too) in the HDMapNet/P-MapNet layout:
rows = lateral ego y, columns = forward ego x, pixel (i, j) centred at ego
((j+0.5)·r - X/2, (i+0.5)·r - Y/2) metres for a patch of X × Y metres at r metres/pixel.

How a prediction becomes one binary mask per class (``num_classes`` = 3: divider, ped_crossing, boundary):

* ``num_classes + 1`` channels (any dtype: logits, probabilities or one-hot): channel 0 is background;
  each pixel belongs to the class of its arg-max channel (HDMapNet/P-MapNet's rule), ties to the lowest
  channel.
* ``num_classes`` channels, floating point: per-class probabilities/scores; a pixel is positive where the
  score is ``>= threshold`` (default 0.5). For logits pass ``threshold=0.0`` (sigmoid(0) = 0.5).
* ``num_classes`` channels, bool or integer: non-zero is positive (binary masks and instance-id masks).

Ground truth must have ``num_classes`` channels; non-zero is positive.

Torch tensors (any device) are accepted by duck typing: anything with ``.detach().cpu().numpy()``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import MetricConfigError, ShapeMismatchError

#: HDMapNet/P-MapNet map classes, in channel order.
CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")


def to_numpy(x: Any) -> np.ndarray:
    """``x`` as a numpy array; torch tensors (any device, with grad or not) are detached and copied to CPU.

    Duck-typed: any object with ``.detach().cpu().numpy()`` is treated as a tensor, so torch is never
    imported here.
    """
    if isinstance(x, np.ndarray):
        return x
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        return np.asarray(x.detach().cpu().numpy())
    return np.asarray(x)


def as_batch(x: Any, name: str) -> np.ndarray:
    """``x`` as an (N, C, H, W) array; a (C, H, W) sample gets a batch axis of 1."""
    arr = to_numpy(x)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4:
        raise ShapeMismatchError(f"{name} must be an (N, C, H, W) or (C, H, W) raster; got shape {tuple(arr.shape)}")
    return arr


def check_pair(pred: np.ndarray, gt: np.ndarray, num_classes: int) -> None:
    """Check that ``pred`` and ``gt`` (both (N, C, H, W)) agree in samples and canvas, and channel counts."""
    if gt.shape[1] != num_classes:
        raise ShapeMismatchError(
            f"ground truth must have {num_classes} channels ({', '.join(CLASSES[:num_classes])}); got {gt.shape[1]}"
        )
    if pred.shape[1] not in (num_classes, num_classes + 1):
        raise ShapeMismatchError(
            f"prediction must have {num_classes} channels (masks/scores) or {num_classes + 1} "
            f"(background first, arg-max); got {pred.shape[1]}"
        )
    if pred.shape[0] != gt.shape[0] or pred.shape[2:] != gt.shape[2:]:
        raise ShapeMismatchError(
            f"prediction {_shape_text(pred)} and ground truth {_shape_text(gt)} differ in samples or canvas size"
        )


def _shape_text(a: np.ndarray) -> str:
    return "(" + ", ".join(str(s) for s in a.shape) + ")"


def pred_masks(pred: np.ndarray, num_classes: int, threshold: float = 0.5) -> np.ndarray:
    """Binary (N, num_classes, H, W) masks of a prediction (see the module docstring for the rule)."""
    if pred.shape[1] == num_classes + 1:
        label = np.argmax(pred, axis=1)
        return label[:, None] == np.arange(1, num_classes + 1).reshape(1, -1, 1, 1)
    if pred.shape[1] != num_classes:
        raise ShapeMismatchError(
            f"prediction must have {num_classes} or {num_classes + 1} channels; got {pred.shape[1]}"
        )
    if pred.dtype == bool:
        return pred
    if np.issubdtype(pred.dtype, np.floating):
        return pred >= threshold
    return pred != 0


def gt_masks(gt: np.ndarray) -> np.ndarray:
    """Binary masks of ground truth: non-zero is positive."""
    return gt if gt.dtype == bool else gt != 0


def class_probabilities(pred: np.ndarray, num_classes: int, logits: bool | None = None) -> np.ndarray | None:
    """Per-class probabilities (N, num_classes, H, W) of a floating-point prediction, else None.

    ``num_classes`` channels: the values themselves clipped to [0, 1] (or their sigmoid when ``logits``).
    ``num_classes + 1`` channels: probabilities of channels 1.. ; the channels are taken as probabilities
    when ``logits`` is False, as logits (soft-maxed) when True, and when None (auto) as probabilities if
    every value lies in [0, 1] and each pixel's channels sum to 1 (±1e-3), else as logits.
    Bool/integer predictions have no scores: None.
    """
    if not np.issubdtype(pred.dtype, np.floating):
        return None
    p = pred.astype(np.float32, copy=False)
    if pred.shape[1] == num_classes:
        if logits:
            return 1.0 / (1.0 + np.exp(-p))
        return np.clip(p, 0.0, 1.0)
    if logits is None:
        logits = not (p.min() >= 0.0 and p.max() <= 1.0 and np.allclose(p.sum(axis=1), 1.0, atol=1e-3))
    if logits:
        e = np.exp(p - p.max(axis=1, keepdims=True))
        p = e / e.sum(axis=1, keepdims=True)
    return p[:, 1:]


@dataclass(frozen=True)
class Canvas:
    """An ego patch of ``range_x`` × ``range_y`` metres (forward × lateral) at ``resolution`` m/pixel."""

    range_x: float
    range_y: float
    resolution: float

    @classmethod
    def make(
        cls, range_m: Sequence[float], resolution: float | None, shape_hw: tuple[int, int] | None = None
    ) -> Canvas:
        """Validate ``range_m = (X, Y)`` metres and ``resolution``; with ``shape_hw`` check (or infer) it.

        ``resolution=None`` infers it from ``shape_hw`` (X / W, which must equal Y / H).
        """
        try:
            range_x, range_y = (float(v) for v in range_m)
        except (TypeError, ValueError):
            raise MetricConfigError(f"range_m must be two numbers (forward, lateral metres); got {range_m!r}") from None
        if resolution is None:
            if shape_hw is None:
                raise MetricConfigError("resolution is needed when the raster shape is unknown")
            resolution = range_x / shape_hw[1]
        resolution = float(resolution)
        if not all(math.isfinite(v) and v > 0 for v in (range_x, range_y, resolution)):
            raise MetricConfigError(
                f"range and resolution must be positive; got range_m={range_m!r}, resolution={resolution!r}"
            )
        canvas = cls(range_x, range_y, resolution)
        if shape_hw is not None:
            h, w = shape_hw
            if not (
                math.isclose(w * resolution, range_x, rel_tol=1e-6)
                and math.isclose(h * resolution, range_y, rel_tol=1e-6)
            ):
                raise ShapeMismatchError(
                    f"a {h}x{w} px raster at {resolution:g} m/px covers {w * resolution:g}x{h * resolution:g} m, "
                    f"not the {range_x:g}x{range_y:g} m range given; check --range/--res"
                )
        return canvas

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return int(round(self.range_y / self.resolution)), int(round(self.range_x / self.resolution))

    def column_x(self, width: int | None = None) -> np.ndarray:
        """Ego x (metres, forward) of each column's pixel centre."""
        w = self.shape[1] if width is None else width
        return (np.arange(w) + 0.5) * self.resolution - self.range_x / 2

    def pixels_to_ego(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(K, 2) ego metres (x forward, y left) of pixel centres (row i, column j)."""
        r = self.resolution
        x = (np.asarray(cols, dtype=np.float64) + 0.5) * r - self.range_x / 2
        y = (np.asarray(rows, dtype=np.float64) + 0.5) * r - self.range_y / 2
        return np.stack([x, y], axis=-1)
