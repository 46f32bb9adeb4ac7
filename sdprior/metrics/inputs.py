"""Metric inputs: arrays or torch tensors in, binary masks / class scores out.

Rasters are (N, C, H, W) (a single (C, H, W) sample is accepted too) in the HDMapNet/P-MapNet layout
of :class:`sdprior.grid.EgoGrid`: rows = lateral ego y, columns = forward ego x (pixel centres:
:meth:`~sdprior.grid.EgoGrid.pixel_to_ego`).

How a prediction becomes one binary mask per class (``num_classes`` = 3: divider, ped_crossing, boundary):

* ``num_classes + 1`` channels (any dtype: logits, probabilities or one-hot): channel 0 is background;
  each pixel belongs to the class of its arg-max channel (HDMapNet/P-MapNet's rule), ties to the lowest
  channel.
* ``num_classes`` channels, floating point: per-class probabilities/scores; a pixel is positive where the
  score is ``>= threshold`` (default 0.5). For logits pass ``threshold=0.0`` (sigmoid(0) = 0.5).
* ``num_classes`` channels, bool or integer: non-zero is positive (binary masks and instance-id masks).

Ground truth must have ``num_classes`` channels; non-zero is positive.

Values are checked as they become masks (:class:`~sdprior.errors.ConfigError`, naming the side and the
sample): NaN prediction scores; a score threshold outside (0, 1] for predictions that are
probabilities (every score in [0, 1]), where it would make no pixel, or every one, positive; ground
truth that is not whole numbers >= 0 (soft labels, NaN, negative values); instance ids that are not
whole numbers >= 0 (:func:`instance_id_values`).

Torch tensors (any device) are accepted by duck typing: anything with ``.detach().cpu().numpy()``
(:class:`TensorLike`); torch is never imported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, TypeAlias, TypeGuard, runtime_checkable

import numpy as np
import numpy.typing as npt

from ..classes import CLASSES, N_CLASSES
from ..errors import ConfigError, ShapeMismatchError
from ..grid import EgoGrid, positive_float
from .defaults import DEFAULT_SCORE_THRESHOLD


@runtime_checkable
class TensorLike(Protocol):
    """A tensor on any device (torch's ``Tensor``): its data is ``x.detach().cpu().numpy()``."""

    def detach(self) -> TensorLike: ...

    def cpu(self) -> TensorLike: ...

    def numpy(self) -> np.ndarray: ...


class HasShape(Protocol):
    """Anything with a ``shape`` (arrays, memory maps, tensors, cache readers)."""

    @property
    def shape(self) -> tuple[int, ...]: ...


class RasterSource(Protocol):
    """An (N, C, H, W) raster set read by sample ranges: ``x.shape`` and ``x[start:stop]`` (numpy arrays
    and memory maps, :class:`sdprior.metrics.io.CacheRasters`, tensors)."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    def __getitem__(self, index: slice, /) -> np.ndarray | TensorLike: ...


#: A numpy array (or anything numpy converts) or a tensor.
ArrayOrTensor: TypeAlias = npt.ArrayLike | TensorLike
#: An (N, C, H, W) or (C, H, W) raster: a numpy array or a tensor.
Raster: TypeAlias = np.ndarray | TensorLike


def to_numpy(x: ArrayOrTensor) -> np.ndarray:
    """``x`` as a numpy array; tensors (any device, with grad or not) are detached and copied to CPU.

    Duck-typed: any object with ``.detach().cpu().numpy()`` is treated as a tensor, so torch is never
    imported here.
    """
    if isinstance(x, np.ndarray):
        return x
    if isinstance(x, TensorLike):
        return np.asarray(x.detach().cpu().numpy())
    return np.asarray(x)


def is_raster(x: object) -> TypeGuard[Raster]:
    """True for a numpy array or a tensor (as opposed to nested lists of vectors)."""
    return isinstance(x, (np.ndarray, TensorLike))


def as_batch(x: Raster, name: str) -> np.ndarray:
    """``x`` as an (N, C, H, W) array; a (C, H, W) sample gets a batch axis of 1."""
    arr = to_numpy(x)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4:
        raise ShapeMismatchError(f"{name} must be an (N, C, H, W) or (C, H, W) raster; got shape {tuple(arr.shape)}")
    return arr


def check_pair(pred: HasShape, gt: HasShape, num_classes: int = N_CLASSES) -> None:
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
    if pred.shape[0] != gt.shape[0] or tuple(pred.shape[2:]) != tuple(gt.shape[2:]):
        raise ShapeMismatchError(
            f"prediction {_shape_text(pred)} and ground truth {_shape_text(gt)} differ in samples or canvas size"
        )


def _shape_text(a: HasShape) -> str:
    return "(" + ", ".join(str(s) for s in a.shape) + ")"


def _first_sample(bad: np.ndarray) -> int:
    """Index (axis 0) of the first sample of an (N, ...) boolean array that has a True."""
    return int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0])


def check_scores(pred: np.ndarray, num_classes: int, threshold: float, first_sample: int = 0) -> None:
    """Check a floating-point (N, C or C+1, H, W) prediction: no NaN scores, and for ``num_classes``
    channels of probabilities (every score in [0, 1]) a ``threshold`` in (0, 1]. ``first_sample``: the
    index of ``pred[0]`` in the whole set (for the message). :class:`~sdprior.errors.ConfigError`."""
    if not np.issubdtype(pred.dtype, np.floating) or pred.size == 0:
        return
    nan = np.isnan(pred)
    if nan.any():
        raise ConfigError(
            f"prediction: NaN scores in sample {first_sample + _first_sample(nan)} "
            f"({int(nan.sum())} in this batch); every score must be a number"
        )
    if pred.shape[1] == num_classes and not 0.0 < threshold <= 1.0 and pred.min() >= 0.0 and pred.max() <= 1.0:
        every = "every" if threshold <= 0 else "no"
        raise ConfigError(
            f"threshold {threshold:g} is outside (0, 1] but the prediction scores are probabilities in [0, 1]: "
            f"{every} pixel would be positive (use a threshold in (0, 1]; 0 is for logits)"
        )


def pred_masks(
    pred: np.ndarray, num_classes: int, threshold: float = DEFAULT_SCORE_THRESHOLD, first_sample: int = 0
) -> np.ndarray:
    """Binary (N, num_classes, H, W) masks of a prediction (see the module docstring for the rule and the
    checks, :func:`check_scores`; ``first_sample`` numbers the samples in messages)."""
    if pred.shape[1] not in (num_classes, num_classes + 1):
        raise ShapeMismatchError(
            f"prediction must have {num_classes} or {num_classes + 1} channels; got {pred.shape[1]}"
        )
    check_scores(pred, num_classes, threshold, first_sample)
    if pred.shape[1] == num_classes + 1:
        label = np.argmax(pred, axis=1)
        return label[:, None] == np.arange(1, num_classes + 1).reshape(1, -1, 1, 1)
    if pred.dtype == bool:
        return pred
    if np.issubdtype(pred.dtype, np.floating):
        return pred >= threshold
    return pred != 0


def check_whole(values: np.ndarray, what: str, first_sample: int = 0, hint: str = "") -> None:
    """:class:`~sdprior.errors.ConfigError` unless every value of the (N, ...) array ``values`` is a whole
    number >= 0 (bool and unsigned arrays always are). ``what`` names the values in the message,
    ``hint`` (if any) ends it."""
    if values.dtype == bool or np.issubdtype(values.dtype, np.unsignedinteger) or values.size == 0:
        return
    if not np.issubdtype(values.dtype, np.integer) and not np.issubdtype(values.dtype, np.floating):
        raise ConfigError(f"{what} must be numbers; got dtype {values.dtype}")
    with np.errstate(invalid="ignore"):
        bad = values < 0
        if np.issubdtype(values.dtype, np.floating):
            bad |= ~np.isfinite(values) | (values != np.floor(values))
    if bad.any():
        k = _first_sample(bad)
        example = values[k][bad[k]].flat[0]
        raise ConfigError(
            f"{what} must be whole numbers >= 0; sample {first_sample + k} holds {example:g}" + (hint and f": {hint}")
        )


def gt_masks(gt: np.ndarray, first_sample: int = 0) -> np.ndarray:
    """Binary masks of ground truth: non-zero is positive; values must be whole numbers >= 0
    (:func:`check_whole`; ``first_sample`` numbers the samples in messages)."""
    if gt.dtype == bool:
        return gt
    check_whole(
        gt,
        "ground truth",
        first_sample,
        "soft labels or scores are not ground truth (prediction and ground truth swapped?)",
    )
    return gt != 0


def instance_id_values(ids: np.ndarray, name: str, num_classes: int = N_CLASSES, first_sample: int = 0) -> np.ndarray:
    """An (N, num_classes, H, W) instance-id raster (0 = background; any whole numbers >= 0, need not be
    consecutive) as an integer array; whole-valued floats are converted. ``name``: "prediction" or
    "ground truth". :class:`~sdprior.errors.ShapeMismatchError` for another channel count,
    :class:`~sdprior.errors.ConfigError` for other values."""
    if ids.shape[1] != num_classes:
        raise ShapeMismatchError(
            f"{name} instance ids must have {num_classes} channels ({', '.join(CLASSES[:num_classes])}); "
            f"got {ids.shape[1]}"
        )
    if ids.dtype == bool:
        raise ConfigError(f"{name} instance ids must be integers, not a bool mask (is it a mask, not instance ids?)")
    check_whole(ids, f"{name} instance ids", first_sample)
    if np.issubdtype(ids.dtype, np.floating):
        return ids.astype(np.int64)
    return ids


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


def check_range(range_m: Sequence[float], resolution: float | None) -> tuple[tuple[float, float], float | None]:
    """``range_m = (X, Y)`` metres as two positive floats and ``resolution`` (m/px) positive or None.

    Raises :class:`~sdprior.errors.ConfigError` naming ``range_m`` / ``resolution``.
    """
    try:
        x, y = range_m
    except (TypeError, ValueError):
        raise ConfigError(f"range_m must be two numbers (forward, lateral metres); got {range_m!r}") from None
    checked = (positive_float("range_m", x), positive_float("range_m", y))
    return checked, None if resolution is None else positive_float("resolution", resolution)


def finite_float(name: str, value: object) -> float:
    """``value`` as a finite number, else :class:`~sdprior.errors.ConfigError` naming ``name``."""
    try:
        number = math.nan if isinstance(value, bool) else float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise ConfigError(f"{name} must be a finite number; got {value!r}")
    return number


def raster_grid(shape_hw: Sequence[int], range_m: Sequence[float], resolution: float | None) -> EgoGrid:
    """:meth:`EgoGrid.from_shape <sdprior.grid.EgoGrid.from_shape>` of a raster of ``shape_hw = (H, W)``
    pixels covering ``range_m = (X, Y)`` metres at ``resolution`` (None: X / W), where a raster that
    does not cover the range is a :class:`~sdprior.errors.ShapeMismatchError` (not a bad range)."""
    h, w = (int(v) for v in shape_hw[-2:])
    (x, y), checked = check_range(range_m, resolution)
    r = x / max(w, 1) if checked is None else checked
    if not (math.isclose(w * r, x, rel_tol=1e-6) and math.isclose(h * r, y, rel_tol=1e-6)):
        raise ShapeMismatchError(
            f"a {h}x{w} px raster at {r:g} m/px covers {w * r:g}x{h * r:g} m, not the {x:g}x{y:g} m range "
            "given; check the range and resolution"
        )
    return EgoGrid.from_shape((h, w), range_m, resolution)


def looks_like_mask(ids: np.ndarray) -> bool:
    """True when an (N, C, H, W) instance-id raster holds only 0 and 1 and some plane's id 1 has several
    8-connected parts: a binary mask given as instance ids, most likely."""
    import cv2

    if ids.size == 0 or ids.max() > 1 or ids.min() < 0:
        return False
    planes = ids.reshape(-1, *ids.shape[2:])
    for plane in planes[planes.reshape(len(planes), -1).any(axis=1)]:
        if cv2.connectedComponents(np.ascontiguousarray(plane, dtype=np.uint8), connectivity=8)[0] > 2:
            return True
    return False
