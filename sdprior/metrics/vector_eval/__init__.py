"""Vector AP of predicted map elements against ground truth, under each codebase's own protocol.

:func:`evaluate_vectors` scores a PRED vector frame against a GT one (schema :mod:`sdprior.vectors.schema`)
under one of :data:`PROTOCOLS`:

``maptr``          MapTR's vector AP exactly as its code computes it (:mod:`.maptr`)
``pmapnet``        P-MapNet's exactly as its code computes it, bugs included (:mod:`.pmapnet`)
``pmapnet-fixed``  P-MapNet's with each step that is a bug corrected (:data:`.pmapnet.FIXED`)

The result (JSON-ready)::

    {"protocol": "maptr", "ap": {"divider": {"0.5": AP, "1.0": AP, "1.5": AP}, "ped_crossing": {...},
     "boundary": {...}}, "map": mean over classes and thresholds,
     "samples": N, "samples_without_prediction": n, "range_m": [X, Y], "resolution": r (pmapnet only),
     "thresholds_m": [0.5, 1.0, 1.5], "counts": {class: {"pred": n, "gt": n}}}

AP in [0, 1]. Under ``maptr`` a class without GT has AP 0 and counts in the mAP (MapTR's mean);
under ``pmapnet`` a class with no instance in any frame is ``None`` (P-MapNet's NaN) and the mAP is the
mean of the others. ``counts`` are the instances each protocol scored: MapTR's GT parts after the cut,
P-MapNet's instance ids of the masks (summed over frames). See ``docs/vector_eval.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from ...errors import ConfigError
from ...grid import positive_float

if TYPE_CHECKING:
    from .inputs import EvalInputs, VectorEvalWarning
    from .pmapnet import FAITHFUL, FIXED, PMapNetOptions

# the protocols' modules (shapely, OpenCV) load on first use, so that building the 'sdprior' parser stays light
_LAZY = {
    "EvalInputs": "inputs",
    "VectorEvalWarning": "inputs",
    "FAITHFUL": "pmapnet",
    "FIXED": "pmapnet",
    "PMapNetOptions": "pmapnet",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: the protocols, by name
PROTOCOLS: tuple[str, ...] = ("maptr", "pmapnet", "pmapnet-fixed")
#: Chamfer-distance thresholds of both protocols, metres
THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
#: the patch of both papers' headline numbers, metres (forward, lateral)
DEFAULT_RANGE_M: tuple[float, float] = (60.0, 30.0)
#: P-MapNet's canvas width in pixels for both of its ranges (60 m at 0.15 m, 120 m at 0.3 m)
PMAPNET_CANVAS_WIDTH = 400

__all__ = [
    "DEFAULT_RANGE_M",
    "FAITHFUL",
    "FIXED",
    "PROTOCOLS",
    "THRESHOLDS_M",
    "EvalInputs",
    "PMapNetOptions",
    "VectorEvalWarning",
    "default_resolution",
    "evaluate_vectors",
]


def default_resolution(range_m: Sequence[float]) -> float:
    """P-MapNet's resolution for a patch: X / 400 m (0.15 m at 60 x 30 m, 0.3 m at 120 x 60 m)."""
    return float(range_m[0]) / PMAPNET_CANVAS_WIDTH


def evaluate_vectors(
    pred: Any,
    gt: Any,
    protocol: str = "maptr",
    range_m: Sequence[float] = DEFAULT_RANGE_M,
    resolution: float | None = None,
    *,
    progress: bool | None = False,
    workers: int = 1,
) -> dict[str, Any]:
    """Vector AP of ``pred`` against ``gt`` (GeoDataFrames of the vector schema) under ``protocol``.

    ``range_m`` = (X forward, Y lateral) metres of the patch centred on the ego; ``resolution`` (metres per
    pixel, P-MapNet protocols only) defaults to :func:`default_resolution`. Samples are GT's; PRED sample
    ids missing from GT are an :class:`~sdprior.errors.InputFileError`, GT samples without PRED rows have
    no prediction (a :class:`VectorEvalWarning` when PRED's own sample list is shorter). ``progress``:
    a tqdm bar on stderr over the frames of the P-MapNet protocols (None: when stderr is a terminal).
    ``workers``: score in that many forked processes (P-MapNet's protocols: chunks of frames; MapTR's:
    its three classes), with the same result as one (:mod:`.parallel`; one process where fork is not
    available).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be a whole number >= 1; got {workers!r}")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol: unknown {protocol!r}; use one of {', '.join(PROTOCOLS)}")
    try:
        rx, ry = (positive_float("range_m", v) for v in range_m)
    except (TypeError, ValueError):
        raise ConfigError(f"range_m must be two positive numbers (forward, lateral metres); got {range_m!r}") from None
    patch = (rx, ry)
    from .inputs import prepare
    from .maptr import evaluate_maptr
    from .pmapnet import FAITHFUL, FIXED, evaluate_pmapnet

    data = prepare(pred, gt)
    result: dict[str, Any] = {"protocol": protocol}
    ap: dict[str, dict[str, float | None]]
    mean: float | None
    if protocol == "maptr":
        if resolution is not None:
            raise ConfigError("resolution: the maptr protocol has no raster; give a resolution to pmapnet only")
        maptr_ap, mean, counts = evaluate_maptr(data, patch, THRESHOLDS_M, workers)
        ap = {name: dict(values) for name, values in maptr_ap.items()}
        extra: dict[str, Any] = {}
    else:
        res = default_resolution(patch) if resolution is None else positive_float("resolution", resolution)
        opts = FAITHFUL if protocol == "pmapnet" else FIXED
        ap, mean, counts = evaluate_pmapnet(data, patch, res, THRESHOLDS_M, opts, progress=progress, workers=workers)
        extra = {"resolution": res, "thickness_px": opts.thickness_px, "iou_gate": opts.iou_gate}
    result.update(
        {
            "ap": ap,
            "map": mean,
            "samples": len(data.sample_ids),
            "samples_without_prediction": data.samples_without_prediction,
            "range_m": [rx, ry],
            "thresholds_m": list(THRESHOLDS_M),
            **extra,
            "counts": counts,
        }
    )
    return result
