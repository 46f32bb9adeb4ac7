"""Map-generation metrics: pooled IoU / mIoU (also by forward-distance band), vectorised Chamfer AP and
a weight-free map realism measure (skeleton-length ratio, fragments per 100 m; :mod:`sdprior.metrics.realism`).

Pure numpy (OpenCV, for thinning, is imported on first use); torch tensors on any device are accepted
by duck typing and torch is never imported. Channel order of the classes:
:data:`sdprior.classes.CLASSES` (divider, ped_crossing, boundary, as in HDMapNet/P-MapNet). Rasters
follow the :class:`sdprior.grid.EgoGrid` layout (rows = lateral y, columns = forward x); see
:mod:`sdprior.metrics.inputs` for the prediction → mask rule, :mod:`sdprior.metrics.iou` and
:mod:`sdprior.metrics.ap` for the definitions, :mod:`sdprior.metrics.evaluation` for the evaluation loop
that ``sdprior eval-rasters`` runs::

    from sdprior.grid import EgoGrid
    from sdprior.metrics import Evaluator

    evaluator = Evaluator(EgoGrid.make((120, 60), 0.3))
    for pred, gt in batches:            # (B, 3 or 4, H, W) arrays or tensors
        evaluator.update(pred, gt)
    evaluator.result()["miou"], evaluator.result()["map"]
"""

from ..classes import CLASSES
from .ap import APAccumulator, APOptions, APResult, average_precision, chamfer_matrix, match_greedy
from .defaults import (
    DEFAULT_BANDS_M,
    DEFAULT_BATCH_SIZE,
    DEFAULT_INTERPOLATION,
    DEFAULT_SCORE_THRESHOLD,
    DEFAULT_STEP_M,
    DEFAULT_THRESHOLDS_M,
    INTERPOLATIONS,
)
from .evaluation import Evaluator, EvaluatorOptions, MetricWarning, evaluate
from .inputs import ArrayOrTensor, Raster, RasterSource, TensorLike, raster_grid, to_numpy
from .io import CacheRasters, load_rasters
from .iou import IoUAccumulator, IoUResult, iou_per_class
from .realism import RealismAccumulator, RealismResult
from .vectorize import instance_mask_to_polylines, mask_to_polylines, thin, trace_skeleton

__all__ = [
    "CLASSES",
    "DEFAULT_BANDS_M",
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_INTERPOLATION",
    "DEFAULT_SCORE_THRESHOLD",
    "DEFAULT_STEP_M",
    "DEFAULT_THRESHOLDS_M",
    "INTERPOLATIONS",
    "APAccumulator",
    "APOptions",
    "APResult",
    "ArrayOrTensor",
    "CacheRasters",
    "Evaluator",
    "EvaluatorOptions",
    "IoUAccumulator",
    "IoUResult",
    "MetricWarning",
    "Raster",
    "RasterSource",
    "RealismAccumulator",
    "RealismResult",
    "TensorLike",
    "average_precision",
    "chamfer_matrix",
    "evaluate",
    "instance_mask_to_polylines",
    "iou_per_class",
    "load_rasters",
    "mask_to_polylines",
    "match_greedy",
    "raster_grid",
    "thin",
    "to_numpy",
    "trace_skeleton",
]
