"""``sdprior align``: measure how far an SD-map store's centre lines lie from an HD map, optionally fit
and apply a correction.

Output (text, or with ``--json`` one JSON object) — keys of the JSON report:

``fit``, ``reference``
    the fit kind (none/translation/rigid/similarity) and what it pulled the SD points onto
    (``lanes``: HD lane centre lines; ``road_centre``: carriageway centres estimated from them).
``transform``
    ``tx_m``, ``ty_m`` (shift at the pivot, metres), ``rotation_deg`` (counter-clockwise), ``scale``,
    ``pivot`` ([x, y], the centre of the sampled SD points) and ``matrix`` (3×3, about the city origin):
    ``x' = scale · R(rotation) · (x − pivot) + pivot + t``.
``icp``
    ``iterations``, ``converged``, ``inliers`` (pairs used in the last iteration), ``last_step_m``
    (how far the last iteration moved the region's corners).
``stats``
    ``before`` and, with a fit, ``after``: each with ``lanes``, ``road_centre`` (SD point -> nearest HD
    line) and ``hd_to_sd`` (HD lane centre point -> nearest SD line), each ``count``, ``median_m``,
    ``p90_m``, ``mean_m``, ``within_1m``, ``within_2m`` (shares).
``histogram``
    ``edges_m`` (bin edges, ``null`` = open end) and ``before`` / ``after`` counts of the SD ->
    reference distances.
``grid``
    3×3 cells over the HD bounds: ``row``, ``col``, ``box``, ``count``, ``before_median_m``,
    ``before_p90_m`` (and ``after_*``).
``settings``, ``hdmap`` (its summary), ``sdmap`` (source, city, lines, sha256), ``seconds``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sdprior.align import (
    DEFAULT_HUBER_M,
    DEFAULT_MARGIN_M,
    DEFAULT_MAX_DISTANCE_M,
    DEFAULT_REACH_M,
    DEFAULT_SPACING_M,
    DEFAULT_TRIM,
    FIT_KINDS,
    REFERENCES,
    ROBUST_KINDS,
)
from sdprior.errors import ConfigError

HELP = "measure (and optionally correct) the offset between an SD-map store and an HD map"
DESCRIPTION = (
    "Sample the SD store's centre lines every --spacing metres on the HD map's roads and report their "
    "distances to the HD lane centre lines and to the carriageway centres estimated from them (median, "
    "p90, histogram, per region). With --fit, a robust ICP fits a translation, rigid or similarity "
    "transform onto --reference and reports its parameters and the residuals after it."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sdmap", required=True, type=Path, metavar="STORE", help="SD-map store (GeoParquet)")
    parser.add_argument(
        "--hdmap",
        required=True,
        type=Path,
        metavar="SRC",
        help="nuScenes map expansion .json, Argoverse 2 log directory or its log_map_archive_*.json",
    )
    parser.add_argument(
        "--fit", choices=FIT_KINDS, default="none", help="transform to fit (default: none, measure only)"
    )
    parser.add_argument(
        "--reference",
        choices=REFERENCES,
        default="lanes",
        help="what the fit pulls SD points onto: HD lane centre lines (default) or the "
        "carriageway centres estimated from them",
    )
    parser.add_argument("--robust", choices=ROBUST_KINDS, default="trimmed", help="robust ICP loss (default: trimmed)")
    parser.add_argument(
        "--trim",
        type=float,
        default=DEFAULT_TRIM,
        help=f"share of closest pairs kept by trimmed ICP (default {DEFAULT_TRIM})",
    )
    parser.add_argument(
        "--huber",
        type=float,
        default=DEFAULT_HUBER_M,
        metavar="M",
        help=f"Huber threshold in metres (default {DEFAULT_HUBER_M})",
    )
    parser.add_argument(
        "--spacing",
        type=float,
        default=DEFAULT_SPACING_M,
        metavar="M",
        help=f"SD sampling step in metres (default {DEFAULT_SPACING_M})",
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=DEFAULT_MARGIN_M,
        metavar="M",
        help=f"grow the HD drivable area by this many metres to form the region (default {DEFAULT_MARGIN_M:g})",
    )
    parser.add_argument(
        "--reach",
        type=float,
        default=DEFAULT_REACH_M,
        metavar="M",
        help=f"keep SD points within this many metres of an HD lane (default {DEFAULT_REACH_M:g})",
    )
    parser.add_argument(
        "--max-distance",
        type=float,
        default=DEFAULT_MAX_DISTANCE_M,
        metavar="M",
        help=f"ICP ignores pairs farther apart than this (default {DEFAULT_MAX_DISTANCE_M:g})",
    )
    parser.add_argument(
        "--apply", type=Path, metavar="OUT.parquet", help="write the corrected SD store here (needs --fit)"
    )
    parser.add_argument(
        "--png", type=Path, metavar="FILE.png", help="draw SD over HD before/after the fit into this PNG"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar (there is none either when stderr is not a terminal)"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="run even when the SD points of --spacing would need more memory than is available "
        "(checked before it starts, with the estimate in the message)",
    )


def run(args: argparse.Namespace) -> int:
    from sdprior.align import align, render_alignment_png, write_aligned_store
    from sdprior.atomicio import AtomicOutputs, check_outputs
    from sdprior.hdmap import load_hdmap
    from sdprior.osm.extract import STORE_SUFFIXES
    from sdprior.store import load_sdmap

    if args.apply is not None and args.fit == "none":
        raise ConfigError("--apply needs a fit: add --fit translation, rigid or similarity")
    check_outputs(
        {"--apply": (args.apply, STORE_SUFFIXES), "--png": (args.png, (".png",))},
        {"--sdmap": args.sdmap, "--hdmap": args.hdmap},
    )
    sdmap = load_sdmap(args.sdmap)
    hdmap = load_hdmap(args.hdmap)
    report = align(
        sdmap,
        hdmap,
        fit=args.fit,
        reference=args.reference,
        robust=args.robust,
        trim=args.trim,
        huber_m=args.huber,
        spacing_m=args.spacing,
        margin_m=args.margin,
        reach_m=args.reach,
        max_distance_m=args.max_distance,
        force=args.force,
        progress=False if args.quiet else None,
    )
    with AtomicOutputs([args.apply, args.png]) as staged:  # both or neither
        if args.apply is not None:
            write_aligned_store(sdmap, report, staged[args.apply])
        if args.png is not None:
            render_alignment_png(report, hdmap, staged[args.png])
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(report.format_text())
        for label, out in (("corrected store", args.apply), ("image", args.png)):
            if out is not None:
                print(f"wrote {label}: {out}")
    return 0
