"""Vectorised average precision with Chamfer-distance matching (HDMapNet/P-MapNet metric), pure numpy.

Inputs, per side (prediction, ground truth), either

* rasters — numpy arrays or torch tensors (N, C, H, W), see :mod:`sdprior.metrics.inputs` for how a
  prediction becomes masks. Each class mask is thinned and traced into polylines
  (:mod:`sdprior.metrics.vectorize`); every polyline is one instance. With ``*_instance_ids=True`` the
  raster holds instance ids (whole numbers >= 0, 0 = background, any values per class, e.g. the
  clusters of an embedding head) and each id is one instance (all its traced parts);
* vectors — a Python list with one entry per sample; an entry is a sequence of C per-class lists (class
  order) or a mapping class name → list; each list holds instances, an instance being a (K, 2) polyline
  in ego metres (x forward, y left) or a list of such parts.

Confidence of a predicted instance: given scores (``pred_confidence``: per-instance floats nested like
the vectors, or an (N, K) / (N, C, K) array indexed by instance id for instance-id rasters); else, for
a floating-point prediction raster, the mean class probability over the instance's skeleton pixels;
else 1.0.

Matching, per sample and class: every polyline is resampled every ``step_m`` metres (default 0.25 m,
plus its end point: :func:`sdprior.geometry.resample_by_step`); the Chamfer distance between a prediction and a ground truth is the mean of the
two directed mean nearest-point distances. For each threshold (default 0.5, 1.0, 1.5 m), predictions
are taken by descending confidence; a prediction is a true positive when its nearest ground truth (by
Chamfer distance, over all of the class's ground truths) is closer than the threshold and not already
taken by a more confident prediction, otherwise a false positive (the VOC / MapTR rule).

AP, per class and threshold, pools every sample's predictions: they are ranked by confidence, tied
confidences forming a single operating point (so the result does not depend on sample order), and
``interpolation`` gives the area under the precision-recall curve: ``"all"`` (default; VOC 2010+
all-points: area under the monotone precision envelope, precision 0 beyond the last recall) or
``"10point"`` (HDMapNet/P-MapNet: mean envelope precision at recalls 0.1, 0.2, ..., 1.0). A class with no
ground truth anywhere has AP NaN (whatever was predicted) and is left out of the mAP; with ground truth
and no prediction AP is 0. mAP is the mean over classes and thresholds of the non-NaN APs.

Instances from semantic masks follow the skeleton's connectivity: a line is split at junctions, and a
predicted line with a gap becomes two instances, each far (in Chamfer distance) from the whole ground
truth line. The metric is therefore strict about fragmentation; predict instance ids to avoid it.
Both sides should carry the same information: masks against masks, or instance ids against instance
ids, score a perfect prediction 1. Masks against instance ids cannot: touching lines merge in a mask
and a line meeting another (or itself) splits at the junction, while the instance ids also split lines
where the map does (e.g. lane-segment ends) — invisible in a mask. The ground truth of ``sdprior gt``
as masks against itself as instance ids scores a mAP of about 0.56 on the nuScenes fixture and 0.42
on the Argoverse 2 log; :class:`sdprior.metrics.Evaluator` warns (:class:`~sdprior.metrics.MetricWarning`).

Differences from HDMapNet's/P-MapNet's evaluation code: that code computes an AP per sample and averages
them, matches by smallest Chamfer distance first regardless of confidence, uses every pixel of an
instance instead of a resampled skeleton, runs on CUDA only with P-MapNet's 600 × 800 canvas, and
P-MapNet also requires a pixel IoU ≥ 0.1 for a match (not done here). Numbers are therefore comparable
across runs of this module, not digit for digit with the papers.

Accumulators over disjoint sample sets (e.g. the ranks of a distributed run) combine with
:meth:`APAccumulator.merge`; the pooled ranking makes the merged figures those of one accumulator over
all the samples.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeAlias, TypedDict, cast

import numpy as np
import numpy.typing as npt

from .. import settings
from ..classes import CLASSES
from ..errors import ConfigError, ShapeMismatchError
from ..geometry import resample_by_step
from ..grid import non_negative_int, positive_float
from .defaults import (
    DEFAULT_INTERPOLATION,
    DEFAULT_MIN_PIXELS,
    DEFAULT_SCORE_THRESHOLD,
    DEFAULT_SPUR_PX,
    DEFAULT_STEP_M,
    DEFAULT_THRESHOLDS_M,
    INTERPOLATIONS,
)
from .inputs import (
    ArrayOrTensor,
    Raster,
    as_batch,
    check_pair,
    check_range,
    class_probabilities,
    finite_float,
    gt_masks,
    instance_id_values,
    is_raster,
    pred_masks,
    raster_grid,
    to_numpy,
)
from .merging import check_mergeable
from .vectorize import instance_pixel_paths, mask_to_pixel_paths

if TYPE_CHECKING:
    from typing_extensions import Unpack

#: An instance of a class: one (K, 2) polyline in ego metres (x forward, y left), or a list of its parts.
Instance: TypeAlias = npt.ArrayLike | Sequence[npt.ArrayLike]
#: One sample of vectors: C per-class lists of instances (class order), or class name (or index) → list.
VectorSample: TypeAlias = Sequence[Sequence[Instance]] | Mapping[str | int, Sequence[Instance]]
#: Vectors: one :data:`VectorSample` per sample.
Vectors: TypeAlias = Sequence[VectorSample]
#: A prediction or ground-truth side: a raster (N, C, H, W) or vectors.
MapInput: TypeAlias = Raster | Vectors
#: Confidences of predicted instances: per-instance floats nested like the vectors, or an (N, K) /
#: (N, C, K) array (or tensor) indexed by instance id for instance-id rasters.
Confidences: TypeAlias = ArrayOrTensor | Sequence[Mapping[str | int, npt.ArrayLike]]
# per sample, per class: (resampled point sets of the instances, their confidences)
_Sample = list[tuple[list[np.ndarray], np.ndarray]]

#: Recall points of the "10point" interpolation (HDMapNet's SAMPLED_RECALLS).
TEN_POINT_RECALLS = np.linspace(0.1, 1.0, 10)

# distance-matrix entries computed at once (float32): bounds memory to ~32 MB per block
_BLOCK = 4_000_000


def _bad_interpolation(interpolation: object) -> ConfigError:
    return ConfigError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}; got {interpolation!r}")


def _pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances (len(a), len(b)) between point sets (metres), exact for equal points."""
    dx = np.subtract.outer(a[:, 0], b[:, 0])
    dy = np.subtract.outer(a[:, 1], b[:, 1])
    dx *= dx
    dy *= dy
    dx += dy
    return np.sqrt(dx, out=dx)


def chamfer_matrix(
    pred: Sequence[npt.ArrayLike], gt: Sequence[npt.ArrayLike], max_distance: float = np.inf
) -> np.ndarray:
    """Symmetric Chamfer distances (P, G), metres, between point sets (each (K, 2), K ≥ 1).

    Chamfer(a, b) = (mean_a min_b |a-b| + mean_b min_a |a-b|) / 2. Pairs whose bounding boxes are at
    least ``max_distance`` apart (a lower bound of their Chamfer distance) are not computed: inf.
    """
    out = np.full((len(pred), len(gt)), np.inf)
    if not len(pred) or not len(gt):
        return out
    # float32 distances: twice as fast as float64, ~1e-5 m precision at 100 m, exact 0 for equal points
    pred32 = [np.asarray(a, dtype=np.float32) for a in pred]
    gt32 = [np.asarray(g, dtype=np.float32) for g in gt]
    g_lo = np.array([g.min(axis=0) for g in gt32])
    g_hi = np.array([g.max(axis=0) for g in gt32])
    for i, a in enumerate(pred32):
        gap = np.maximum(0.0, np.maximum(g_lo - a.max(axis=0), a.min(axis=0) - g_hi))
        cand = np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) < max_distance)
        if cand.size == 0:
            continue
        lengths = np.array([len(gt32[j]) for j in cand])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        b = np.concatenate([gt32[j] for j in cand])
        rows = max(1, _BLOCK // len(b))
        a_to_b = np.empty((len(a), cand.size), np.float32)
        b_min = np.full(len(b), np.inf, np.float32)
        for r0 in range(0, len(a), rows):
            d = _pairwise(a[r0 : r0 + rows], b)
            a_to_b[r0 : r0 + rows] = np.minimum.reduceat(d, starts, axis=1)
            np.minimum(b_min, d.min(axis=0), out=b_min)
        a_mean = a_to_b.mean(axis=0, dtype=np.float64)
        b_mean = np.add.reduceat(b_min.astype(np.float64), starts) / lengths
        out[i, cand] = 0.5 * (a_mean + b_mean)
    return out


def match_greedy(cd: np.ndarray, confidence: np.ndarray, threshold: float) -> np.ndarray:
    """True-positive flags (P,) of predictions against ground truths given their Chamfer matrix (P, G).

    By descending confidence (ties: input order), a prediction is a TP when its nearest ground truth is
    closer than ``threshold`` and no more confident prediction took it.
    """
    n_pred, n_gt = cd.shape
    tp = np.zeros(n_pred, dtype=bool)
    if n_pred == 0 or n_gt == 0:
        return tp
    order = np.argsort(-np.asarray(confidence, dtype=np.float64), kind="stable")
    nearest = cd.argmin(axis=1)[order]
    close = cd.min(axis=1)[order] < threshold
    candidates = np.flatnonzero(close)
    _, first = np.unique(nearest[candidates], return_index=True)
    tp[order[candidates[first]]] = True
    return tp


def precision_recall(confidence: np.ndarray, tp: np.ndarray, n_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """Precision and recall at each distinct confidence, from the most confident down.

    Predictions with equal confidence enter together (one operating point).
    """
    confidence = np.asarray(confidence, dtype=np.float64)
    order = np.argsort(-confidence, kind="stable")
    conf, hits = confidence[order], np.asarray(tp, dtype=bool)[order]
    if conf.size == 0 or n_gt <= 0:
        return np.zeros(0), np.zeros(0)
    tps = np.cumsum(hits)
    last = np.flatnonzero(np.append(conf[1:] != conf[:-1], True))  # end of each run of equal confidence
    tps = tps[last]
    return tps / (last + 1.0), tps / float(n_gt)


def ap_from_curve(precision: np.ndarray, recall: np.ndarray, interpolation: str = DEFAULT_INTERPOLATION) -> float:
    """Area under a precision-recall curve ("all": VOC all-points; "10point": HDMapNet's sampled recalls)."""
    if interpolation not in INTERPOLATIONS:
        raise _bad_interpolation(interpolation)
    if recall.size == 0:
        return 0.0
    envelope = np.maximum.accumulate(precision[::-1])[::-1]  # best precision at this recall or beyond
    if interpolation == "all":
        widths = np.diff(np.concatenate([[0.0], recall]))
        return float((widths * envelope).sum())
    idx = np.searchsorted(recall, TEN_POINT_RECALLS - 1e-9, side="left")  # first recall >= r
    values = np.where(idx < recall.size, envelope[np.minimum(idx, recall.size - 1)], 0.0)
    return float(values.mean())


@dataclass
class APResult:
    """AP per class × threshold (NaN: no ground truth), with the counts and curves behind it."""

    classes: tuple[str, ...]
    thresholds: tuple[float, ...]
    ap: np.ndarray  # (C, T)
    n_gt: np.ndarray  # (C,)
    n_pred: np.ndarray  # (C,)
    curves: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def map(self) -> float:
        """Mean of the non-NaN APs over classes and thresholds (NaN if none)."""
        finite = self.ap[~np.isnan(self.ap)]
        return float(finite.mean()) if finite.size else float("nan")

    def to_dict(self) -> dict[str, object]:
        """JSON-ready: ``ap`` (class → threshold label, e.g. "0.5" → value) and ``map`` (NaN stays NaN)."""
        return {
            "ap": {
                c: {f"{t:g}": float(self.ap[ci, ti]) for ti, t in enumerate(self.thresholds)}
                for ci, c in enumerate(self.classes)
            },
            "map": self.map,
        }


def _instance_parts(instance: Instance) -> list[np.ndarray]:
    """An instance given as one (K, 2) polyline or a list of parts → list of (K, 2) float arrays."""
    try:
        arr: np.ndarray | None = np.asarray(to_numpy(cast(ArrayOrTensor, instance)), dtype=np.float64)
    except ValueError:  # ragged: a list of parts of different lengths
        arr = None
    if arr is not None and arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None]
    if arr is not None and arr.ndim == 2:
        parts = [arr]
    else:
        parts = [np.asarray(to_numpy(p), dtype=np.float64) for p in cast(Sequence[ArrayOrTensor], instance)]
    if not parts:
        raise ShapeMismatchError("an instance needs at least one (K, 2) polyline; got an empty one")
    for p in parts:
        if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
            raise ShapeMismatchError(
                f"a polyline must be a (K, 2) array of ego metres with K >= 1; got shape {p.shape}"
            )
    return parts


def _confidences(values: ArrayOrTensor, flat: bool = True) -> np.ndarray:
    """Confidence scores as float64 (flattened unless ``flat`` is False); they must be finite."""
    try:
        conf = np.asarray(to_numpy(values), dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapeMismatchError(f"pred_confidence must hold numbers; got {values!r}"[:200]) from None
    if not np.isfinite(conf).all():
        raise ConfigError("pred_confidence must be finite numbers (no NaN or inf)")
    return conf.reshape(-1) if flat else conf


class APOptions(TypedDict, total=False):
    """The keyword arguments of :class:`APAccumulator` (also accepted by :func:`average_precision`)."""

    range_m: Sequence[float]
    resolution: float | None
    thresholds_m: Sequence[float]
    step_m: float
    interpolation: str
    threshold: float
    logits: bool | None
    classes: Sequence[str]
    spur_px: int
    min_pixels: int


class APAccumulator:
    """Accumulates vectorised-AP matches over batches; ``compute()`` gives AP per class × threshold.

    ``range_m`` (X forward, Y lateral metres) and ``resolution`` (m/px, None = X / W) place raster
    pixels in ego metres; ``thresholds_m`` are the Chamfer thresholds (metres), ``step_m`` the
    resampling step; ``threshold`` binarises C-channel float predictions; ``logits`` says how to read
    float scores for confidences (see :func:`sdprior.metrics.inputs.class_probabilities`); ``spur_px``
    and ``min_pixels`` tune skeleton tracing (:func:`sdprior.metrics.vectorize.trace_skeleton`).
    Picklable; :meth:`merge` adds another accumulator's matches (its samples must be disjoint).
    """

    def __init__(
        self,
        range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
        resolution: float | None = None,
        *,
        thresholds_m: Sequence[float] = DEFAULT_THRESHOLDS_M,
        step_m: float = DEFAULT_STEP_M,
        interpolation: str = DEFAULT_INTERPOLATION,
        threshold: float = DEFAULT_SCORE_THRESHOLD,
        logits: bool | None = None,
        classes: Sequence[str] = CLASSES,
        spur_px: int = DEFAULT_SPUR_PX,
        min_pixels: int = DEFAULT_MIN_PIXELS,
    ) -> None:
        try:
            self.thresholds = tuple(float(t) for t in thresholds_m)
        except (TypeError, ValueError):
            self.thresholds = ()
        if not self.thresholds or not all(np.isfinite(t) and t > 0 for t in self.thresholds):
            raise ConfigError(f"thresholds_m: Chamfer thresholds must be positive metres; got {thresholds_m!r}")
        self.step_m = positive_float("step_m", step_m)
        if interpolation not in INTERPOLATIONS:
            raise _bad_interpolation(interpolation)
        self.range_m, self.resolution = check_range(range_m, resolution)
        self.interpolation = interpolation
        self.threshold = finite_float("threshold", threshold)
        self.logits = logits
        self.classes = tuple(classes)
        self.spur_px = non_negative_int("spur_px", spur_px)
        self.min_pixels = non_negative_int("min_pixels", min_pixels)
        self.reset()

    def reset(self) -> None:
        """Forget every batch added so far."""
        n, t = len(self.classes), len(self.thresholds)
        self._n_gt = np.zeros(n, np.int64)
        self._conf: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._tp: list[list[list[np.ndarray]]] = [[[] for _ in range(t)] for _ in range(n)]
        self.samples = 0

    def _config(self) -> tuple[object, ...]:
        return (
            self.range_m,
            self.resolution,
            self.thresholds,
            self.step_m,
            self.interpolation,
            self.threshold,
            self.logits,
            self.classes,
            self.spur_px,
            self.min_pixels,
        )

    def merge(self, other: APAccumulator) -> APAccumulator:
        """Add ``other``'s matches (samples disjoint from this one's): the figures are then those of one
        accumulator over both sample sets (predictions are ranked over all of them). ``other`` must have
        the same configuration (:class:`~sdprior.errors.ConfigError` otherwise). Returns ``self``."""
        check_mergeable(
            self,
            other,
            "AP accumulators of different configurations",
            "range_m, resolution, thresholds_m, step_m, interpolation, threshold, logits, classes, spur_px, min_pixels",
        )
        self._n_gt += other._n_gt
        for c in range(len(self.classes)):
            self._conf[c].extend(other._conf[c])
            for t in range(len(self.thresholds)):
                self._tp[c][t].extend(other._tp[c][t])
        self.samples += other.samples
        return self

    # -- inputs → per-sample, per-class instances (resampled point sets) and confidences -------------
    def _from_vectors(self, data: Vectors, name: str, scores: Confidences | None = None) -> list[_Sample]:
        samples = []
        # vectors' confidences are nested like the vectors, floats in place of polylines
        score_samples = None if scores is None else cast(Sequence[VectorSample], scores)
        for n, entry in enumerate(data):
            per_class = self._class_lists(entry, name)
            score_class = None if score_samples is None else self._class_lists(score_samples[n], f"{name} confidence")
            sample = []
            for c, instances in enumerate(per_class):
                points = [self._points(_instance_parts(inst)) for inst in instances]
                if score_class is not None:
                    conf = _confidences(cast(ArrayOrTensor, score_class[c]))
                    if conf.size != len(points):
                        raise ShapeMismatchError(
                            f"sample {n}, class {self.classes[c]}: {conf.size} confidences for {len(points)} polylines"
                        )
                else:
                    conf = np.ones(len(points))
                sample.append((points, conf))
            samples.append(sample)
        return samples

    def _class_lists(self, entry: VectorSample, name: str) -> list[Sequence[Instance]]:
        if isinstance(entry, Mapping):
            unknown = set(entry) - set(self.classes) - set(range(len(self.classes)))
            if unknown:
                raise ShapeMismatchError(
                    f"{name}: unknown classes {sorted(map(str, unknown))}; expected {', '.join(self.classes)}"
                )
            return [entry.get(c, entry.get(i, [])) for i, c in enumerate(self.classes)]
        lists = list(entry)
        if len(lists) != len(self.classes):
            raise ShapeMismatchError(
                f"{name}: each sample needs {len(self.classes)} class lists ({', '.join(self.classes)}); got {len(lists)}"
            )
        return lists

    def _points(self, parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([resample_by_step(p, self.step_m) for p in parts])

    def _from_raster(
        self, arr: np.ndarray, is_pred: bool, instance_ids: bool, confidence: Confidences | None
    ) -> list[_Sample]:
        n_cls = len(self.classes)
        grid = raster_grid(arr.shape[2:], self.range_m, self.resolution)
        probs = None
        conf_table = None
        name = "prediction" if is_pred else "ground truth"
        if instance_ids:
            masks = instance_id_values(arr, name, n_cls, self.samples)
            conf_table = None if confidence is None else _confidences(cast(ArrayOrTensor, confidence), flat=False)
            if conf_table is not None and (conf_table.ndim not in (2, 3) or conf_table.shape[0] != arr.shape[0]):
                raise ShapeMismatchError(
                    f"pred_confidence must be (N, K) or (N, C, K) with N = {arr.shape[0]}; got {conf_table.shape}"
                )
        else:
            if confidence is not None:
                raise ConfigError(
                    "pred_confidence applies to vector or instance-id predictions; mask confidences come from float scores"
                )
            if not is_pred and arr.shape[1] != n_cls:
                raise ShapeMismatchError(
                    f"ground truth must have {n_cls} channels ({', '.join(self.classes)}); got {arr.shape[1]}"
                )
            masks = pred_masks(arr, n_cls, self.threshold, self.samples) if is_pred else gt_masks(arr, self.samples)
            probs = class_probabilities(arr, n_cls, self.logits) if is_pred else None
        out = []
        for n in range(arr.shape[0]):
            sample = []
            for c in range(n_cls):
                points, conf = [], []
                if instance_ids:
                    for inst_id, parts in instance_pixel_paths(masks[n, c], self.spur_px, self.min_pixels).items():
                        points.append(self._points([grid.pixel_to_ego(p[:, 0], p[:, 1]) for p in parts]))
                        conf.append(self._id_confidence(conf_table, n, c, inst_id))
                else:
                    for p in mask_to_pixel_paths(masks[n, c], self.spur_px, self.min_pixels):
                        points.append(self._points([grid.pixel_to_ego(p[:, 0], p[:, 1])]))
                        conf.append(1.0 if probs is None else float(probs[n, c, p[:, 0], p[:, 1]].mean()))
                sample.append((points, np.asarray(conf, dtype=np.float64)))
            out.append(sample)
        return out

    @staticmethod
    def _id_confidence(table: np.ndarray | None, n: int, c: int, inst_id: int) -> float:
        if table is None:
            return 1.0
        row = table[n] if table.ndim == 2 else table[n, c]
        if inst_id >= row.shape[-1]:
            raise ShapeMismatchError(
                f"pred_confidence has {row.shape[-1]} entries per sample; instance id {inst_id} has none"
            )
        return float(row[inst_id])

    def _side(self, data: MapInput, is_pred: bool, instance_ids: bool, confidence: Confidences | None) -> list[_Sample]:
        name = "prediction" if is_pred else "ground truth"
        if is_raster(data):
            return self._from_raster(as_batch(data, name), is_pred, instance_ids, confidence)
        return self._from_vectors(cast(Vectors, data), name, confidence)

    # -- public ---------------------------------------------------------------------------------------
    def update(
        self,
        pred: MapInput,
        gt: MapInput,
        pred_confidence: Confidences | None = None,
        pred_instance_ids: bool = False,
        gt_instance_ids: bool = False,
    ) -> None:
        """Add a batch of predictions and ground truths (rasters or vectors, see the module docstring)."""
        if is_raster(pred) and is_raster(gt):
            p, g = as_batch(pred, "prediction"), as_batch(gt, "ground truth")
            check_pair(p, g, len(self.classes))
            pred, gt = p, g
        pred_side = self._side(pred, True, pred_instance_ids, pred_confidence)
        gt_side = self._side(gt, False, gt_instance_ids, None)
        if len(pred_side) != len(gt_side):
            raise ShapeMismatchError(f"{len(pred_side)} prediction samples but {len(gt_side)} ground-truth samples")
        max_t = max(self.thresholds)
        for pred_sample, gt_sample in zip(pred_side, gt_side):
            for c, ((p_pts, p_conf), (g_pts, _)) in enumerate(zip(pred_sample, gt_sample)):
                self._n_gt[c] += len(g_pts)
                if not p_pts:
                    continue
                cd = chamfer_matrix(p_pts, g_pts, max_distance=max_t)
                self._conf[c].append(p_conf)
                for t, thr in enumerate(self.thresholds):
                    self._tp[c][t].append(match_greedy(cd, p_conf, thr))
        self.samples += len(gt_side)

    def compute(self) -> APResult:
        """AP per class × threshold over everything added so far."""
        n_cls, n_thr = len(self.classes), len(self.thresholds)
        ap = np.full((n_cls, n_thr), np.nan)
        n_pred = np.zeros(n_cls, np.int64)
        curves = {}
        for c in range(n_cls):
            conf = np.concatenate(self._conf[c]) if self._conf[c] else np.zeros(0)
            n_pred[c] = conf.size
            if self._n_gt[c] == 0:
                continue
            for t in range(n_thr):
                tp = np.concatenate(self._tp[c][t]) if self._tp[c][t] else np.zeros(0, bool)
                precision, recall = precision_recall(conf, tp, int(self._n_gt[c]))
                curves[(c, t)] = (precision, recall)
                ap[c, t] = ap_from_curve(precision, recall, self.interpolation)
        return APResult(self.classes, self.thresholds, ap, self._n_gt.copy(), n_pred, curves)


def average_precision(
    pred: MapInput,
    gt: MapInput,
    pred_confidence: Confidences | None = None,
    *,
    pred_instance_ids: bool = False,
    gt_instance_ids: bool = False,
    **options: Unpack[APOptions],
) -> APResult:
    """One-shot :class:`APAccumulator`: ``options`` are its constructor's keywords (:class:`APOptions`),
    the others :meth:`APAccumulator.update`'s."""
    acc = APAccumulator(**options)
    acc.update(pred, gt, pred_confidence, pred_instance_ids=pred_instance_ids, gt_instance_ids=gt_instance_ids)
    return acc.compute()
