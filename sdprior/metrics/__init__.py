"""Map-generation metrics: pooled IoU / mIoU (also by forward-distance band) and vectorised Chamfer AP.

Pure numpy (plus OpenCV for thinning); torch tensors on any device are accepted by duck typing and
torch is never imported. Channel order of the classes: :data:`CLASSES` (divider, ped_crossing,
boundary, as in HDMapNet/P-MapNet). Rasters follow the project layout (rows = lateral y, columns =
forward x); see :mod:`sdprior.metrics.inputs` for the prediction → mask rule,
:mod:`sdprior.metrics.iou` and :mod:`sdprior.metrics.ap` for the definitions::

    from sdprior.metrics import IoUAccumulator, APAccumulator
    iou, ap = IoUAccumulator(range_m=(120, 60)), APAccumulator(range_m=(120, 60))
    for pred, gt in batches:            # (B, 3 or 4, H, W) arrays or tensors
        iou.update(pred, gt)
        ap.update(pred, gt)
    iou.compute().miou, ap.compute().map
"""

from .ap import (
    DEFAULT_STEP_M,
    DEFAULT_THRESHOLDS_M,
    APAccumulator,
    APResult,
    average_precision,
    chamfer_matrix,
    match_greedy,
    resample_polyline,
)
from .inputs import CLASSES, Canvas, MetricConfigError, to_numpy
from .iou import DEFAULT_BANDS_M, IoUAccumulator, IoUResult, iou_per_class
from .vectorize import instance_mask_to_polylines, mask_to_polylines, thin, trace_skeleton

__all__ = [
    "CLASSES",
    "DEFAULT_BANDS_M",
    "DEFAULT_STEP_M",
    "DEFAULT_THRESHOLDS_M",
    "APAccumulator",
    "APResult",
    "Canvas",
    "IoUAccumulator",
    "IoUResult",
    "MetricConfigError",
    "average_precision",
    "chamfer_matrix",
    "instance_mask_to_polylines",
    "iou_per_class",
    "mask_to_polylines",
    "match_greedy",
    "resample_polyline",
    "thin",
    "to_numpy",
    "trace_skeleton",
]
