"""Defaults of the map metrics, in one place (the raster defaults live in :mod:`sdprior.settings`)."""

from __future__ import annotations

#: Forward-distance band edges of IoU by band, metres of |x_ego|.
DEFAULT_BANDS_M: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 120.0)
#: Chamfer-distance thresholds of AP, metres.
DEFAULT_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
#: Resampling step along polylines for AP, metres.
DEFAULT_STEP_M = 0.25
#: Score threshold of C-channel floating-point predictions (probabilities; 0.0 for logits).
DEFAULT_SCORE_THRESHOLD = 0.5
#: AP interpolations: VOC all-points, or HDMapNet's mean precision at 10 recall points.
INTERPOLATIONS: tuple[str, ...] = ("all", "10point")
DEFAULT_INTERPOLATION = "all"
#: Samples evaluated at once by :func:`sdprior.metrics.evaluate`.
DEFAULT_BATCH_SIZE = 64
#: Skeleton tracing: spurs of at most this many pixels are pruned.
DEFAULT_SPUR_PX = 5
#: Skeleton tracing: polylines of fewer pixels are dropped.
DEFAULT_MIN_PIXELS = 3
