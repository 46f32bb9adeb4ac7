"""``sdprior eval-rasters``: IoU / mIoU (also by forward-distance band) and vectorised Chamfer AP of
predicted map rasters against ground truth.

PRED and GT are ``.npy`` arrays (N, 3, H, W) in channel order divider, ped_crossing, boundary; PRED
may also be float scores (N, 3, H, W; thresholded at ``--threshold``) or (N, 4, H, W) with channel 0
background (arg-max). A directory is read as an sdprior training cache: its ``gt`` array for GT,
the array named by ``--pred-array`` (default ``pred``; ``sd`` scores the SD prior itself when it has
the three classes' channels) for PRED, read through :class:`sdprior.cache.dataset.CacheDataset`. Arrays are memory-mapped and evaluated in batches of
``--batch`` samples, so large evaluation sets need little memory. Definitions: :mod:`sdprior.metrics`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sdprior.errors import InputFileError
from sdprior.metrics import CLASSES, APAccumulator, Canvas, IoUAccumulator
from sdprior.metrics.ap import DEFAULT_STEP_M, DEFAULT_THRESHOLDS_M, INTERPOLATIONS
from sdprior.metrics.inputs import MetricConfigError, check_pair
from sdprior.metrics.iou import DEFAULT_BANDS_M
from sdprior.settings import DEFAULT_RANGE_M

from ..raster_args import parse_range


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers; got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval-rasters",
        help="IoU, mIoU (by distance band) and Chamfer AP of predicted map rasters",
        description="Evaluate predicted HD-map rasters against ground truth: per-class IoU and mIoU "
        "(pooled over samples, also by forward-distance band) and vectorised AP with Chamfer-distance "
        "matching. Classes: " + ", ".join(CLASSES) + ".",
    )
    parser.add_argument(
        "pred", metavar="PRED", help=".npy (N, 3, H, W) masks/scores or (N, 4, H, W) scores with background first"
    )
    parser.add_argument("gt", metavar="GT", help=".npy (N, 3, H, W) ground-truth masks (or a cache directory)")
    parser.add_argument(
        "--range",
        dest="range_m",
        type=parse_range,
        default=DEFAULT_RANGE_M,
        metavar="XxY",
        help="patch size, forward x lateral metres (default 120x60)",
    )
    parser.add_argument(
        "--res",
        type=float,
        default=None,
        metavar="M",
        help="metres per pixel (default: range / raster width; checked against the raster)",
    )
    parser.add_argument(
        "--bands",
        type=_floats,
        default=DEFAULT_BANDS_M,
        metavar="EDGES",
        help="forward-distance band edges, metres of |x| (default 0,30,60,90,120)",
    )
    parser.add_argument(
        "--thresholds",
        type=_floats,
        default=DEFAULT_THRESHOLDS_M,
        metavar="M,M,...",
        help="Chamfer-distance thresholds of AP, metres (default 0.5,1.0,1.5)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=0.5,
        help="score threshold of 3-channel float predictions (default 0.5; 0 for logits)",
    )
    parser.add_argument(
        "--step",
        type=float,
        default=DEFAULT_STEP_M,
        metavar="M",
        help=f"polyline resampling step for AP, metres (default {DEFAULT_STEP_M:g})",
    )
    parser.add_argument(
        "--interp",
        choices=INTERPOLATIONS,
        default="all",
        help="AP interpolation: all-points (VOC) or HDMapNet's 10 recall points (default all)",
    )
    parser.add_argument("--pred-instance-ids", action="store_true", help="PRED holds instance ids (0 = background)")
    parser.add_argument("--gt-instance-ids", action="store_true", help="GT holds instance ids (0 = background)")
    parser.add_argument(
        "--pred-array", default="pred", metavar="NAME", help="array of a PRED cache directory to score (default pred)"
    )
    parser.add_argument("--batch", type=int, default=64, help="samples evaluated at once (default 64)")
    parser.add_argument("--no-ap", action="store_true", help="skip the (slower) vectorised AP")
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of tables")
    parser.set_defaults(func=run)


class _CacheArray:
    """(N, C, H, W) read-only view of one array of a training cache, read sample by sample.

    Wraps :class:`sdprior.cache.dataset.CacheDataset` (memory-mapped chunks), so only the batch being
    evaluated is in memory. Supports ``.shape``, ``.ndim``, ``.dtype`` and slicing by sample.
    """

    def __init__(self, dataset: Any, name: str, path: Path) -> None:
        if len(dataset) == 0:
            raise InputFileError(f"cache {path} holds no samples")
        first = np.asarray(dataset[0][name])
        self._dataset, self._name = dataset, name
        self.shape = (len(dataset), *first.shape)
        self.ndim, self.dtype = len(self.shape), first.dtype

    def __getitem__(self, index: slice) -> np.ndarray:
        rows = range(*index.indices(self.shape[0]))
        return np.stack([np.asarray(self._dataset[i][self._name]) for i in rows])


def _load_cache(path: Path, array: str) -> Any:
    """One array of a training cache directory, read batch by batch through :class:`CacheDataset`."""
    from sdprior.cache.dataset import CacheDataset

    return _CacheArray(CacheDataset(path, arrays=[array]), array, path)


def _load_rasters(path: str | Path, array: str) -> Any:
    """A raster array (memory-mapped where possible) from an ``.npy`` file or a cache directory.

    ``array`` names the cache array to read from a directory (``"gt"`` or ``"pred"``).
    """
    path = Path(path)
    if path.is_dir():
        data = _load_cache(path, array)
        if len(data.shape) != 4:
            raise InputFileError(f"cache {path}: array {array!r} has shape {tuple(data.shape)}; expected (N, C, H, W)")
        return data
    if not path.exists():
        raise InputFileError(f"file not found: {path}")
    try:
        data = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputFileError(f"{path} is not a readable .npy array ({reason})") from None
    if not isinstance(data, np.ndarray):  # an .npz archive
        data.close()
        raise InputFileError(f"{path} is an .npz archive; save one (N, C, H, W) array with numpy.save (.npy)")
    if data.ndim == 3:
        data = data[None]
    if data.ndim != 4:
        raise InputFileError(f"{path} holds an array of shape {data.shape}; expected (N, C, H, W)")
    return data


def evaluate(pred: Any, gt: Any, args: argparse.Namespace) -> dict[str, Any]:
    """Metrics of ``pred`` vs ``gt`` (N, C, H, W) in batches; the JSON-ready result object."""
    check_pair(pred, gt, len(CLASSES))
    canvas = Canvas.make(args.range_m, args.res, gt.shape[2:])
    if args.batch < 1:
        raise MetricConfigError(f"--batch must be at least 1; got {args.batch}")
    iou = IoUAccumulator(args.range_m, canvas.resolution, args.bands, args.threshold)
    ap = None
    if not args.no_ap:
        ap = APAccumulator(args.range_m, canvas.resolution, args.thresholds, args.step, args.interp, args.threshold)
    for start in range(0, gt.shape[0], args.batch):
        p = np.asarray(pred[start : start + args.batch])
        g = np.asarray(gt[start : start + args.batch])
        iou.update(p, g)  # instance ids count as masks (non-zero)
        if ap is not None:
            ap.update(p, g, pred_instance_ids=args.pred_instance_ids, gt_instance_ids=args.gt_instance_ids)
    result: dict[str, Any] = {"samples": int(gt.shape[0]), **iou.compute().as_dict(), "ap": None, "map": None}
    if ap is not None:
        result.update(ap.compute().as_dict())
    result["config"] = {
        "range_m": list(args.range_m),
        "resolution_m": canvas.resolution,
        "canvas_px": list(gt.shape[2:]),
        "thresholds_m": list(args.thresholds),
        "step_m": args.step,
        "interpolation": args.interp,
    }
    return result


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def _pct(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{100 * value:.2f}"


def format_tables(result: dict[str, Any]) -> str:
    """Readable tables (percent) of an :func:`evaluate` result."""
    cfg = result["config"]
    h, w = cfg["canvas_px"]
    lines = [
        f"samples: {result['samples']}   canvas: {cfg['range_m'][0]:g} x {cfg['range_m'][1]:g} m "
        f"at {cfg['resolution_m']:g} m/px ({h} x {w} px)",
        "",
    ]
    head = "".join(f"{c:>14}" for c in (*CLASSES, "mean"))
    lines.append(f"{'IoU (%)':16}{head}")
    lines.append(
        f"{'all':16}" + "".join(f"{_pct(result['iou'][c]):>14}" for c in CLASSES) + f"{_pct(result['miou']):>14}"
    )
    for label, values in result["iou_by_band"].items():
        lines.append(f"{label + ' m':16}" + "".join(f"{_pct(values[c]):>14}" for c in (*CLASSES, "mean")))
    if result["ap"] is not None:
        lines += ["", f"{'AP (%)':16}{head}"]
        for t in cfg["thresholds_m"]:
            key = f"{t:g}"
            row = [result["ap"][c][key] for c in CLASSES]
            finite = [v for v in row if not math.isnan(v)]
            mean = sum(finite) / len(finite) if finite else float("nan")
            lines.append(f"{'CD < ' + key + ' m':16}" + "".join(f"{_pct(v):>14}" for v in (*row, mean)))
        per_class = []
        for c in CLASSES:
            vals = [v for v in result["ap"][c].values() if not math.isnan(v)]
            per_class.append(sum(vals) / len(vals) if vals else float("nan"))
        lines.append(f"{'mean':16}" + "".join(f"{_pct(v):>14}" for v in per_class) + f"{_pct(result['map']):>14}")
        lines.append(
            f"mAP: {_pct(result['map'])}  (AP: {cfg['interpolation']} interpolation, "
            f"step {cfg['step_m']:g} m; - = no ground truth)"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    pred = _load_rasters(args.pred, args.pred_array)
    gt = _load_rasters(args.gt, "gt")
    try:
        result = evaluate(pred, gt, args)
    except MemoryError:
        raise InputFileError(f"out of memory evaluating {args.pred}; lower --batch (now {args.batch})") from None
    if args.json:
        print(json.dumps(_json_safe(result), indent=2))
    else:
        print(format_tables(result))
    return 0
