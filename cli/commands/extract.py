"""``sdprior extract``: OpenStreetMap (or an extracted vector file) -> city-frame SD-map store."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdprior.frames import FRAMES
from sdprior.osm.categories import PRESETS
from sdprior.settings import DEFAULT_MARGIN_M, DEFAULT_PRESET, data_dir


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


HELP = "extract a city's SD map from OSM into a GeoParquet store"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # read when the parser is built: SDPRIOR_DATA_DIR may change between calls
    parser.description = (
        "Read highway ways from an OSM file (.osm.pbf, .osm, .osm.bz2, .osm.gz) or an extracted vector "
        "file (.shp, .geojson, .gpkg, .parquet), project them to the city frame, clip to the city extent "
        f"plus a margin and write a GeoParquet store (default under {data_dir()}/sdmaps/)."
    )
    parser.add_argument("--city", required=True, help="city name or alias (see 'sdprior cities')")
    parser.add_argument("--cities", metavar="FILE", help="TOML or JSON file of user-defined cities")
    parser.add_argument("--osm", metavar="FILE", help="input file (default: the embedded extract, boston-seaport only)")
    parser.add_argument(
        "--preset", default=DEFAULT_PRESET, help=f"category preset: {', '.join(PRESETS)} (default {DEFAULT_PRESET})"
    )
    parser.add_argument("--include-service", action="store_true", help="also keep highway=service")
    parser.add_argument(
        "--include", type=_csv, default=[], metavar="CAT,...", help="highway values or categories to add"
    )
    parser.add_argument(
        "--exclude", type=_csv, default=[], metavar="CAT,...", help="highway values or categories to drop"
    )
    parser.add_argument(
        "--keep-tunnels", action="store_true", help="keep underground ways (tunnel=yes/building_passage, layer<0)"
    )
    parser.add_argument(
        "--margin",
        default=DEFAULT_MARGIN_M,  # checked by the library (margin_m), so a bad value is one line naming --margin
        metavar="M",
        help=f"metres added around the city extent before clipping (default {DEFAULT_MARGIN_M:g})",
    )
    parser.add_argument(
        "--frame", metavar="F", help=f"map frame: {', '.join(FRAMES)}, those the city has (default: the city's)"
    )
    parser.add_argument(
        "--out", metavar="FILE.parquet", help="output store (default: in the data directory, where --city finds it)"
    )


def run(args: argparse.Namespace) -> int:
    from sdprior.osm.extract import extract_store

    sdmap = extract_store(
        args.city,
        osm=args.osm,
        out=args.out,
        preset=args.preset,
        include_service=args.include_service,
        include=args.include,
        exclude=args.exclude,
        margin_m=args.margin,
        frame=args.frame,
        keep_tunnels=args.keep_tunnels,
        cities_file=args.cities,
    )
    meta = sdmap.metadata
    km = float(sdmap.column("length_m").sum()) / 1000
    print(
        f"{meta['city']}: {len(sdmap)} ways, {km:.2f} km "
        f"({meta['preset']}{', +service' if meta['include_service'] else ''}; frame {meta['frame']}) "
        f"from {meta['source']} -> {sdmap.path}"
    )
    print(_how_to_use(sdmap.path, meta["city"], args.cities))
    return 0


def _how_to_use(path: Path | None, city: str, cities_file: str | None) -> str:
    """Which flag finds the store just written: --city when the routing rule picks it, else --sdmap."""
    from sdprior.errors import ConfigError
    from sdprior.routing import store_choice

    try:
        chosen, _ = store_choice(city, cities_file)
    except ConfigError:
        return (
            f"use it with --sdmap {path} (--city {city} refuses to choose: there are several stores of {city} "
            f"in {data_dir() / 'sdmaps'} and no default-options one)"
        )
    if chosen is not None and path is not None and chosen.resolve() == path.resolve():
        return f"use it with --city {city} (or --sdmap {path})"
    if chosen is None:
        from sdprior.osm.extract import embedded_osm_path

        where = data_dir() / "sdmaps"
        if embedded_osm_path(city) is not None:
            return (
                f"use it with --sdmap {path} (--city {city} uses the default-options store in {where}, "
                "built from the embedded data on first use)"
            )
        return f"use it with --sdmap {path} (--city {city} looks for stores in {where} only: extract without --out)"
    return f"use it with --sdmap {path} (--city {city} uses {chosen})"
