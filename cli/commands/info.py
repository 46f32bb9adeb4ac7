"""``sdprior info``: summarise an SD-map store (ways and km per highway value and category, metadata)."""

from __future__ import annotations

import argparse
import json

HELP = "summarise an SD-map store"
DESCRIPTION = "Way count and km per highway value and category, bounds and metadata."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", metavar="STORE", help="GeoParquet store written by 'sdprior extract'")
    parser.add_argument("--json", action="store_true", help="print a JSON object")


def _options(meta: dict[str, object]) -> str:
    """The extract flags the store was made with (the city's frame is the default where it is known)."""
    from sdprior.errors import CityError
    from sdprior.osm.extract import describe_options

    try:
        return describe_options(meta, str(meta.get("city")))
    except CityError:  # a user city whose cities file is not at hand
        return describe_options({k: v for k, v in meta.items() if k != "frame"})


def run(args: argparse.Namespace) -> int:
    from sdprior.store import load_sdmap

    summary = load_sdmap(args.store).to_dict()
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    meta = summary["metadata"]
    print(f"{summary['path']}: {summary['ways']} ways, {summary['km']:.2f} km")
    if meta:
        print(f"  city {meta.get('city')} ({meta.get('dataset')}), frame {meta.get('frame')}: {meta.get('crs')}")
        preset = (
            meta.get("preset") if meta.get("source_has_tags", True) else "none (untagged source: every line is a road)"
        )
        print(
            f"  source {meta.get('source')} sha256 {meta.get('source_sha256', '')[:16]}..., preset {preset}, "
            f"margin {meta.get('margin_m')} m, {meta.get('tool')}, created {meta.get('created')}"
        )
        print(f"  extracted with {_options(meta)}")
    if summary["bounds"]:
        print("  bounds (m): " + ", ".join(f"{v:.1f}" for v in summary["bounds"]))
    for title, key in (("category", "by_category"), ("highway", "by_highway")):
        print(f"  {title:16} {'ways':>6} {'km':>9}")
        for name, row in sorted(summary[key].items(), key=lambda kv: -kv[1]["km"]):
            print(f"    {name:14} {row['ways']:6d} {row['km']:9.3f}")
    return 0
