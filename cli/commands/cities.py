"""``sdprior cities``: list the built-in and user-defined cities with their map frames."""

from __future__ import annotations

import argparse
import json

HELP = "list cities and their map frames"
DESCRIPTION = "List the nuScenes maps, Argoverse 2 cities and user-defined cities."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cities", metavar="FILE", help="TOML or JSON file of user-defined cities")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of a table")


def run(args: argparse.Namespace) -> int:
    from sdprior.cities import load_registry

    cities = load_registry(args.cities).cities
    if args.json:
        print(json.dumps([c.to_dict() for c in cities], indent=2))
        return 0
    print(f"{'name':26} {'dataset':9} {'origin (lat, lon)':38} {'extent (m)':18} {'frame':17} aliases")
    for c in cities:
        extent = f"{c.extent[0]:.1f} x {c.extent[1]:.1f}" if c.extent else "unknown (no clip)"
        origin = f"{c.origin_lat:.9f}, {c.origin_lon:.9f}"
        frame = c.default_frame + (f" {c.utm_zone}N" if c.utm_zone else "")
        print(f"{c.name:26} {c.dataset:9} {origin:38} {extent:18} {frame:17} {', '.join(c.aliases)}")
    return 0
