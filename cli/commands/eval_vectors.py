"""``sdprior eval-vectors``: vector AP of predicted map elements (GeoParquet) against ground truth, under
MapTR's protocol, P-MapNet's, or P-MapNet's with its bugs fixed (:mod:`sdprior.metrics.vector_eval`).

PRED and GT are vector files of the schema of :mod:`sdprior.vectors.schema` (``pmapnet predict --vectors``,
``sdprior gt --vectors``). This module only maps flags to :func:`sdprior.metrics.vector_eval.evaluate_vectors`
and formats the table.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from sdprior.classes import CLASSES

from ..raster_args import parse_range

HELP = "vector AP of predicted map elements (GeoParquet) under MapTR's or P-MapNet's protocol"
DESCRIPTION = (
    "Score predicted map elements against ground truth (GeoParquet files: sample_id, class, score, "
    "geometry) with the vector AP of MapTR (--protocol maptr), of P-MapNet exactly as its code computes "
    "it (pmapnet), or of P-MapNet with its bugs fixed (pmapnet-fixed). Thresholds 0.5, 1.0, 1.5 m; "
    "see docs/vector_eval.md for each protocol's steps."
)
PARAMETER_FLAGS = {"protocol": "--protocol", "resolution": "--res"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sdprior.metrics.vector_eval import DEFAULT_RANGE_M, PROTOCOLS

    parser.add_argument("pred", metavar="PRED.parquet", help="predicted elements (with a score column)")
    parser.add_argument("gt", metavar="GT.parquet", help="ground-truth elements ('sdprior gt --vectors')")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="maptr", help="whose AP to compute (default maptr)")
    parser.add_argument(
        "--range",
        dest="range_m",
        type=parse_range,
        default=DEFAULT_RANGE_M,
        metavar="XxY",
        help=f"patch, forward x lateral metres (default {DEFAULT_RANGE_M[0]:g}x{DEFAULT_RANGE_M[1]:g}, "
        "both papers' headline patch)",
    )
    parser.add_argument(
        "--res",
        type=float,
        default=None,
        metavar="M",
        help="metres per pixel of the P-MapNet protocols' canvas (default X/400: 0.15 at 60x30, 0.3 at 120x60)",
    )
    parser.add_argument(
        "--workers",
        type=_workers,
        default=1,
        metavar="N",
        help="score in N processes, one core each (the same result; default 1)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as a JSON object")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar (there is none either when stderr is not a terminal)"
    )


def _workers(text: str) -> int:
    """``--workers``: a whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1; got {text!r}")
    return value


def _pct(value: float | None) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{100 * value:.2f}"


def format_table(result: dict[str, Any]) -> str:
    """A readable table (percent) of an :func:`~sdprior.metrics.vector_eval.evaluate_vectors` result."""
    keys = [f"{float(t)}" for t in result["thresholds_m"]]
    head = "".join(f"{c:>14}" for c in (*CLASSES, "mean"))
    rx, ry = result["range_m"]
    canvas = f" at {result['resolution']:g} m/px" if "resolution" in result else ""
    lines = [
        f"protocol: {result['protocol']}   samples: {result['samples']}   patch: {rx:g} x {ry:g} m{canvas}",
        "",
        f"{'AP (%)':16}{head}",
    ]
    for key in keys:
        row = [result["ap"][c][key] for c in CLASSES]
        finite = [v for v in row if v is not None]
        mean = sum(finite) / len(finite) if finite else None
        lines.append(f"{'CD <= ' + key + ' m':16}" + "".join(f"{_pct(v):>14}" for v in (*row, mean)))
    lines += [
        "",
        f"{'instances':16}"
        + "".join(f"{str(c['pred']) + ' / ' + str(c['gt']):>14}" for c in (result["counts"][n] for n in CLASSES)),
        f"mAP: {_pct(result['map'])}   (instances: predicted / ground truth, as the protocol counts them; "
        "- = no instance)",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from sdprior.metrics.vector_eval import evaluate_vectors
    from sdprior.vectors import read_vectors

    gt = read_vectors(args.gt, "gt")
    pred = read_vectors(args.pred, "pred")
    progress = False if args.quiet else None
    result = evaluate_vectors(pred, gt, args.protocol, args.range_m, args.res, progress=progress, workers=args.workers)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0
