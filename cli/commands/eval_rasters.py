"""``sdprior eval-rasters``: IoU / mIoU (also by forward-distance band) and vectorised Chamfer AP of
predicted map rasters against ground truth.

PRED and GT are ``.npy`` arrays (N, 3, H, W) in channel order divider, ped_crossing, boundary; PRED
may also be float scores (N, 3, H, W; thresholded at ``--threshold``) or (N, 4, H, W) with channel 0
background (arg-max); with ``--pred-instance-ids`` / ``--gt-instance-ids`` a side holds instance ids
(0 background, any whole numbers per class). An ``.npz`` archive gives its array ``pred`` / ``gt`` (or
its only array). A directory is read as an sdprior training cache: its ``gt`` array for GT
(``instances`` with ``--gt-instance-ids``), the array named by ``--pred-array`` (default ``pred``;
``sd`` scores the SD prior itself when it has the three classes' channels) for PRED
(:func:`sdprior.metrics.load_rasters`). Arrays are memory-mapped and evaluated in batches of
``--batch`` samples by :func:`sdprior.metrics.evaluate` (a progress bar on stderr when it is a
terminal, none with ``--quiet``), so large evaluation sets need little memory. ``--realism`` adds the
skeleton-length ratio and fragments per 100 m of GT (:mod:`sdprior.metrics.realism`). Definitions:
:mod:`sdprior.metrics`. This module only maps flags to those calls and formats the tables.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from sdprior.classes import CLASSES
from sdprior.errors import InputFileError
from sdprior.metrics import defaults, evaluate, load_rasters, raster_grid

from ..raster_args import add_range_argument, progress_from_args


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers; got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def _listed(values: tuple[float, ...]) -> str:
    return ",".join(f"{v:g}" for v in values)


HELP = "IoU, mIoU (by distance band) and Chamfer AP of predicted map rasters"
DESCRIPTION = (
    "Evaluate predicted HD-map rasters against ground truth: per-class IoU and mIoU "
    "(pooled over samples, also by forward-distance band) and vectorised AP with Chamfer-distance "
    "matching. Classes: " + ", ".join(CLASSES) + "."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "pred",
        metavar="PRED",
        help=".npy/.npz (N, 3, H, W) masks/scores or (N, 4, H, W) scores with background first (or a cache directory)",
    )
    parser.add_argument(
        "gt", metavar="GT", help=".npy/.npz (N, 3, H, W) ground-truth masks or instance ids (or a cache directory)"
    )
    add_range_argument(parser, "patch size, forward x lateral metres (default {default})")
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
        default=defaults.DEFAULT_BANDS_M,
        metavar="EDGES",
        help=f"forward-distance band edges, metres of |x| (default {_listed(defaults.DEFAULT_BANDS_M)})",
    )
    parser.add_argument(
        "--thresholds",
        type=_floats,
        default=defaults.DEFAULT_THRESHOLDS_M,
        metavar="M,M,...",
        help=f"Chamfer-distance thresholds of AP, metres (default {_listed(defaults.DEFAULT_THRESHOLDS_M)})",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=defaults.DEFAULT_SCORE_THRESHOLD,
        help="score threshold of 3-channel float predictions "
        f"(default {defaults.DEFAULT_SCORE_THRESHOLD:g}; 0 for logits)",
    )
    parser.add_argument(
        "--step",
        type=float,
        default=defaults.DEFAULT_STEP_M,
        metavar="M",
        help=f"polyline resampling step for AP, metres (default {defaults.DEFAULT_STEP_M:g})",
    )
    parser.add_argument(
        "--interp",
        choices=defaults.INTERPOLATIONS,
        default=defaults.DEFAULT_INTERPOLATION,
        help="AP interpolation: all-points (VOC) or HDMapNet's 10 recall points "
        f"(default {defaults.DEFAULT_INTERPOLATION})",
    )
    parser.add_argument(
        "--pred-instance-ids",
        action="store_true",
        help="PRED holds instance ids (0 = background; any whole numbers, e.g. an embedding head's clusters)",
    )
    parser.add_argument(
        "--gt-instance-ids",
        action="store_true",
        help="GT holds instance ids (0 = background), e.g. 'sdprior gt --instances' (a cache's instances array)",
    )
    parser.add_argument(
        "--pred-array",
        default="pred",
        metavar="NAME",
        help="array of a PRED cache directory or .npz archive to score (default pred)",
    )
    parser.add_argument(
        "--batch",
        type=int,
        default=defaults.DEFAULT_BATCH_SIZE,
        help=f"samples evaluated at once (default {defaults.DEFAULT_BATCH_SIZE})",
    )
    parser.add_argument("--no-ap", action="store_true", help="skip the (slower) vectorised AP")
    parser.add_argument(
        "--realism",
        action="store_true",
        help="also the map realism measure: skeleton-length ratio pred/GT and fragments per 100 m of GT, by band",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of tables")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar (there is none either when stderr is not a terminal)"
    )


def _pct(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{100 * value:.2f}"


def _mean(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None and not math.isnan(v)]
    return sum(finite) / len(finite) if finite else None


def _num(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.2f}"


def realism_table(realism: dict[str, Any]) -> list[str]:
    """Lines of the realism table of a result's ``realism`` object (None: no GT length)."""
    head = "".join(f"{c:>16}" for c in CLASSES)
    levels = [("all", realism), *((label + " m", values) for label, values in realism["by_band"].items())]
    lines = [f"{'length pred/GT':16}{head}"]
    for label, values in levels:
        lines.append(f"{label:16}" + "".join(f"{_num(values['length_ratio'][c]):>16}" for c in CLASSES))
    lines += ["", f"{'frag./100m p/GT':16}{head}"]
    for label, values in levels:
        cells = (
            f"{_num(values['fragments_per_100m'][c])} / {_num(values['gt_fragments_per_100m'][c])}" for c in CLASSES
        )
        lines.append(f"{label:16}" + "".join(f"{cell:>16}" for cell in cells))
    lines.append("(skeleton length ratio; predicted / GT pieces per 100 m of GT skeleton; - = no GT)")
    return lines


def format_tables(result: dict[str, Any]) -> str:
    """Readable tables (percent) of an :func:`sdprior.metrics.evaluate` result (None: no value)."""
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
            lines.append(f"{'CD < ' + key + ' m':16}" + "".join(f"{_pct(v):>14}" for v in (*row, _mean(row))))
        per_class = [_mean(list(result["ap"][c].values())) for c in CLASSES]
        lines.append(f"{'mean':16}" + "".join(f"{_pct(v):>14}" for v in per_class) + f"{_pct(result['map']):>14}")
        lines.append(
            f"mAP: {_pct(result['map'])}  (AP: {cfg['interpolation']} interpolation, "
            f"step {cfg['step_m']:g} m; - = no ground truth)"
        )
    if result.get("realism") is not None:
        lines += ["", *realism_table(result["realism"])]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    pred = load_rasters(args.pred, args.pred_array)
    gt = load_rasters(args.gt, "instances" if args.gt_instance_ids else "gt")
    grid = raster_grid(gt.shape[2:], args.range_m, args.res)
    try:
        result = evaluate(
            pred,
            gt,
            grid,
            batch_size=args.batch,
            progress=progress_from_args(args),
            bands_m=args.bands,
            thresholds_m=args.thresholds,
            step_m=args.step,
            threshold=args.threshold,
            interpolation=args.interp,
            ap=not args.no_ap,
            pred_instance_ids=args.pred_instance_ids,
            gt_instance_ids=args.gt_instance_ids,
            realism=args.realism,
        )
    except MemoryError:
        raise InputFileError(f"out of memory evaluating {args.pred}; lower --batch (now {args.batch})") from None
    print(json.dumps(result, indent=2) if args.json else format_tables(result))
    return 0
