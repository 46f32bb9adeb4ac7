"""The evaluation loop: IoU / mIoU (also by forward-distance band) and vectorised AP of predicted map
rasters, as ``sdprior eval-rasters`` and a model's validation both run it.

:class:`Evaluator` holds one :class:`~sdprior.metrics.IoUAccumulator` and one
:class:`~sdprior.metrics.APAccumulator` on an :class:`~sdprior.grid.EgoGrid`; :func:`evaluate` feeds
it an (N, C, H, W) raster set batch by batch. The result is the JSON object that
``sdprior eval-rasters --json`` prints::

    from sdprior.grid import EgoGrid
    from sdprior.metrics import Evaluator, evaluate, load_rasters

    result = evaluate(load_rasters("pred.npy", "pred"), load_rasters("gt.npy"), EgoGrid.make((120, 60), 0.3))

    evaluator = Evaluator(EgoGrid.make((120, 60), 0.3))   # e.g. one per rank of a distributed run
    for pred, gt in batches:                              # arrays or tensors, any device
        evaluator.update(pred, gt)
    # torch.distributed.all_gather_object(gathered, evaluator); then on rank 0:
    merged = functools.reduce(Evaluator.merge, gathered[1:], gathered[0])
    merged.result()["miou"]
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from ..errors import ConfigError, ShapeMismatchError
from ..grid import EgoGrid, positive_int
from . import defaults
from .ap import APAccumulator
from .inputs import Raster, RasterSource, as_batch, check_pair, instance_id_values, looks_like_mask, to_numpy
from .iou import IoUAccumulator
from .merging import check_mergeable
from .realism import RealismAccumulator

if TYPE_CHECKING:
    from typing_extensions import Unpack

#: Progress callback of :func:`evaluate`: called with (samples done, samples in all) after each batch.
ProgressCallback = Callable[[int, int], None]

#: mAP that a perfect prediction scores when one side is masks and the other instance ids (the AP of
#: the ground truth of ``sdprior gt`` as masks against itself as instance ids): what tracing instances
#: out of a mask costs, measured on the repository's fixtures (README, "AP of masks against instance ids").
MASK_VS_IDS_MAP = {"nuScenes fixture": 0.56, "AV2 log": 0.42}


class MetricWarning(UserWarning):
    """An evaluation that runs but whose figures are likely not what was meant (masks scored against
    instance ids, a binary mask given as instance ids, logits thresholded as probabilities)."""


def _mask_vs_ids_message(pred_instance_ids: bool) -> str:
    measured = ", ".join(f"{100 * v:.0f} % on the {k}" for k, v in MASK_VS_IDS_MAP.items())
    if pred_instance_ids:
        return (
            "AP of prediction instance ids against ground-truth masks: the ground-truth instances are traced out of "
            "the masks, where touching lines merge and lines split at junctions, so even a perfect prediction scores "
            f"well below 100 % (mAP {measured}); give instance-id ground truth too (gt_instance_ids, "
            "--gt-instance-ids; 'sdprior gt --instances') or score masks against masks"
        )
    return (
        "AP of prediction masks against ground-truth instance ids: instances traced out of a mask merge where lines "
        f"touch and split at junctions, so even a perfect mask prediction scores well below 100 % (mAP {measured}); "
        "give the prediction as instance ids too (pred_instance_ids, --pred-instance-ids) or score masks against masks"
    )


class EvaluatorOptions(TypedDict, total=False):
    """The keyword arguments of :class:`Evaluator` (also accepted by :func:`evaluate`)."""

    bands_m: Sequence[float] | None
    thresholds_m: Sequence[float]
    step_m: float
    threshold: float
    interpolation: str
    ap: bool
    pred_instance_ids: bool
    gt_instance_ids: bool
    realism: bool


class Evaluator:
    """IoU / mIoU / IoU by band and (optionally) vectorised AP over batches of rasters on ``grid``.

    ``bands_m``: forward-distance band edges (metres of |x_ego|; None: no bands); ``thresholds_m``:
    Chamfer thresholds of AP (metres); ``step_m``: polyline resampling step of AP (metres);
    ``threshold``: score threshold of C-channel float predictions (0.0 for logits);
    ``interpolation``: ``"all"`` or ``"10point"``; ``ap=False`` skips AP; ``pred_instance_ids`` /
    ``gt_instance_ids``: the rasters hold instance ids (0 = background); ``realism=True`` adds the
    skeleton-length ratio and fragments per 100 m (:mod:`sdprior.metrics.realism`, instance ids count
    as masks there). Bad values raise :class:`~sdprior.errors.ConfigError` naming the parameter.

    Picklable (it holds numpy arrays and lists only), so the evaluators of the ranks of a distributed
    run can be gathered (``torch.distributed.all_gather_object``) and combined with :meth:`merge`.
    """

    def __init__(
        self,
        grid: EgoGrid,
        *,
        bands_m: Sequence[float] | None = defaults.DEFAULT_BANDS_M,
        thresholds_m: Sequence[float] = defaults.DEFAULT_THRESHOLDS_M,
        step_m: float = defaults.DEFAULT_STEP_M,
        threshold: float = defaults.DEFAULT_SCORE_THRESHOLD,
        interpolation: str = defaults.DEFAULT_INTERPOLATION,
        ap: bool = True,
        pred_instance_ids: bool = False,
        gt_instance_ids: bool = False,
        realism: bool = False,
    ) -> None:
        if not isinstance(grid, EgoGrid):
            raise ConfigError(f"grid must be an EgoGrid; got {type(grid).__name__}")
        self.grid = grid
        self.pred_instance_ids = bool(pred_instance_ids)
        self.gt_instance_ids = bool(gt_instance_ids)
        self.iou = IoUAccumulator(grid.range_m, grid.resolution, bands_m=bands_m, threshold=threshold)
        # built even without AP: it validates (and keeps) the AP settings the result reports
        ap_accumulator = APAccumulator(
            grid.range_m,
            grid.resolution,
            thresholds_m=thresholds_m,
            step_m=step_m,
            interpolation=interpolation,
            threshold=threshold,
        )
        self.thresholds_m = ap_accumulator.thresholds
        self.step_m = ap_accumulator.step_m
        self.interpolation = ap_accumulator.interpolation
        self.ap: APAccumulator | None = ap_accumulator if ap else None
        self.realism: RealismAccumulator | None = None
        if realism:
            self.realism = RealismAccumulator(grid.range_m, grid.resolution, bands_m=bands_m, threshold=threshold)
        self._checked_ids = False  # the first batch with instance ids is checked for binary masks
        self._checked_scores = False  # the first batch of thresholded scores is checked for logits
        if ap and self.pred_instance_ids != self.gt_instance_ids:
            warnings.warn(_mask_vs_ids_message(self.pred_instance_ids), MetricWarning, stacklevel=2)

    @property
    def samples(self) -> int:
        """Samples added so far."""
        return self.iou.samples

    def update(self, pred: Raster, gt: Raster) -> None:
        """Add a batch: ``pred`` (N, C or C+1, H, W) masks, scores or instance ids, ``gt`` (N, C, H, W);
        numpy arrays or tensors (any device). Rasters must be of this evaluator's grid."""
        p = as_batch(pred, "prediction")
        g = as_batch(gt, "ground truth")
        check_pair(p, g, len(self.iou.classes))
        self._check_shape(g.shape[2:])
        # instance ids are checked (also for the IoU alone, ap=False) and made integers: the IoU counts
        # them as masks (non-zero)
        if self.pred_instance_ids:
            p = instance_id_values(p, "prediction", len(self.iou.classes), self.samples)
        if self.gt_instance_ids:
            g = instance_id_values(g, "ground truth", len(self.iou.classes), self.samples)
        self._warn_once(p, g)
        self.iou.update(p, g)
        if self.ap is not None:
            self.ap.update(p, g, pred_instance_ids=self.pred_instance_ids, gt_instance_ids=self.gt_instance_ids)
        if self.realism is not None:
            self.realism.update(p, g)

    def _warn_once(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """:class:`MetricWarning` for instance ids that look like a binary mask and for scores that look
        like logits but are thresholded at the probabilities' default (each checked on one batch)."""
        if not self._checked_ids and (self.pred_instance_ids or self.gt_instance_ids):
            sides = [
                (pred, self.pred_instance_ids, "prediction", "pred"),
                (gt, self.gt_instance_ids, "ground truth", "gt"),
            ]
            if any(flag and arr.any() for arr, flag, _, _ in sides):
                self._checked_ids = True
                for arr, flag, name, key in sides:
                    if flag and looks_like_mask(arr):
                        warnings.warn(
                            f"the {name} given as instance ids holds only the ids 0 and 1, and some id 1 has several "
                            f"separate parts: each class of a sample then counts as one instance; if it is a binary "
                            f"mask, score it as one (drop {key}_instance_ids, --{key}-instance-ids)",
                            MetricWarning,
                            stacklevel=3,
                        )
        thresholded = np.issubdtype(pred.dtype, np.floating) and pred.shape[1] == len(self.iou.classes)
        if not self._checked_scores and thresholded and not self.pred_instance_ids and pred.size:
            self._checked_scores = True
            low, high = float(pred.min()), float(pred.max())
            if self.iou.threshold == defaults.DEFAULT_SCORE_THRESHOLD and (low < 0.0 or high > 1.0):
                warnings.warn(
                    f"the prediction scores range from {low:g} to {high:g}, not [0, 1]: logits? they are thresholded "
                    f"at {defaults.DEFAULT_SCORE_THRESHOLD:g} as if probabilities; for logits use threshold 0 "
                    "(--threshold 0)",
                    MetricWarning,
                    stacklevel=3,
                )

    def _check_shape(self, shape_hw: Sequence[int]) -> None:
        h, w = (int(v) for v in shape_hw)
        if (h, w) != self.grid.shape:
            raise ShapeMismatchError(
                f"a {h}x{w} px raster does not fit the evaluator's {self.grid.range_x:g}x{self.grid.range_y:g} m "
                f"grid at {self.grid.resolution:g} m/px ({self.grid.height}x{self.grid.width} px); check range and "
                "resolution"
            )

    def reset(self) -> None:
        """Forget every batch added so far."""
        self.iou.reset()
        if self.ap is not None:
            self.ap.reset()
        if self.realism is not None:
            self.realism.reset()

    def _config(self) -> tuple[object, ...]:
        return self.grid, self.pred_instance_ids, self.gt_instance_ids, self.ap is not None, self.realism is not None

    def merge(self, other: Evaluator) -> Evaluator:
        """Add ``other``'s state (samples disjoint from this one's): the result is then that of one
        evaluator over both sample sets. ``other`` must have the same grid and options
        (:class:`~sdprior.errors.ConfigError` otherwise). Returns ``self``."""
        check_mergeable(
            self,
            other,
            "evaluators of different grids or options",
            "grid, pred_instance_ids, gt_instance_ids, ap, realism",
        )
        self.iou.merge(other.iou)
        if self.ap is not None and other.ap is not None:
            self.ap.merge(other.ap)
        if self.realism is not None and other.realism is not None:
            self.realism.merge(other.realism)
        return self

    def result(self) -> dict[str, Any]:
        """The metrics so far as the JSON object ``sdprior eval-rasters --json`` prints (NaN → None).

        Keys: ``samples``; ``iou`` (class → IoU), ``miou``, ``iou_by_band`` (band label, e.g. ``"0-30"``
        → class → IoU and ``"mean"``); ``ap`` (class → threshold label, e.g. ``"0.5"`` → AP; None
        without AP) and ``map`` (None without AP); ``realism`` only with ``realism=True``
        (:meth:`sdprior.metrics.RealismResult.to_dict`); ``config``: ``range_m`` [X, Y], ``resolution_m``,
        ``canvas_px`` [H, W], ``thresholds_m``, ``step_m``, ``interpolation``.
        """
        result: dict[str, object] = {"samples": self.samples, **self.iou.compute().to_dict(), "ap": None, "map": None}
        if self.ap is not None:
            result.update(self.ap.compute().to_dict())
        if self.realism is not None:
            result["realism"] = self.realism.compute().to_dict()
        result["config"] = {
            "range_m": list(self.grid.range_m),
            "resolution_m": self.grid.resolution,
            "canvas_px": list(self.grid.shape),
            "thresholds_m": list(self.thresholds_m),
            "step_m": self.step_m,
            "interpolation": self.interpolation,
        }
        return _json_safe(result)


def _json_safe(obj: object) -> Any:
    """NaN floats → None, recursively through dicts and lists."""
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def evaluate(
    pred: RasterSource,
    gt: RasterSource,
    grid: EgoGrid,
    *,
    batch_size: int = defaults.DEFAULT_BATCH_SIZE,
    progress: bool | ProgressCallback | None = False,
    **evaluator_options: Unpack[EvaluatorOptions],
) -> dict[str, Any]:
    """Metrics of ``pred`` vs ``gt`` on ``grid``: :meth:`Evaluator.result` after feeding an
    :class:`Evaluator` (built with ``evaluator_options``) ``batch_size`` samples at a time.

    ``pred`` and ``gt`` are (N, C, H, W) raster sets read by sample slices: numpy arrays, memory maps,
    :func:`~sdprior.metrics.load_rasters` results, tensors. ``progress``: False (default), silent; True,
    a tqdm bar on stderr; None, a tqdm bar when stderr is a terminal (as :mod:`sdprior.raster`'s
    streams); a callable, called with (samples done, samples in all) after each batch.
    """
    batch_size = positive_int("batch_size", batch_size)
    evaluator = Evaluator(grid, **evaluator_options)
    check_pair(pred, gt, len(evaluator.iou.classes))
    evaluator._check_shape(gt.shape[2:])
    total = int(gt.shape[0])
    bar = None
    if progress is True or progress is None:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="evaluating", unit=" samples", disable=None if progress is None else False)
    try:
        for start in range(0, total, batch_size):
            stop = min(start + batch_size, total)
            # plain ndarrays (memory-map slices lose their subclass), tensors copied to the CPU
            evaluator.update(np.asarray(to_numpy(pred[start:stop])), np.asarray(to_numpy(gt[start:stop])))
            if bar is not None:
                bar.update(stop - start)
            elif callable(progress):
                progress(stop, total)
    finally:
        if bar is not None:
            bar.close()
    return evaluator.result()
