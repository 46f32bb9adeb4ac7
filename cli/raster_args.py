"""Raster and SD-map options shared by ``sdprior rasterize``, ``sdprior gt`` and ``sdprior cache``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from sdprior.errors import SdpriorError
from sdprior.settings import CHANNEL_MODES

if TYPE_CHECKING:
    from sdprior.poses.poseset import PoseSet
from sdprior.settings import DEFAULT_RANGE_M, DEFAULT_RESOLUTION_M, DEFAULT_THICKNESS_PX


class RasterOptionError(SdpriorError):
    """Malformed --range/--res/--thickness option."""


def parse_range(text: str) -> tuple[float, float]:
    """``"120x60"`` -> (120.0, 60.0): patch length forward x width sideways, metres."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        length, width = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LENGTHxWIDTH in metres, e.g. 120x60 (got {text!r})") from None
    if not (0 < length < float("inf") and 0 < width < float("inf")):
        raise argparse.ArgumentTypeError(f"range must be positive and finite (got {text!r})")
    return length, width


def add_patch_arguments(parser: argparse.ArgumentParser) -> None:
    """--range, --res, --thickness / --thickness-m."""
    group = parser.add_argument_group("patch")
    default_range = f"{DEFAULT_RANGE_M[0]:g}x{DEFAULT_RANGE_M[1]:g}"
    group.add_argument(
        "--range",
        dest="range_m",
        type=parse_range,
        default=DEFAULT_RANGE_M,
        metavar="XxY",
        help=f"patch length forward x width sideways, metres (default {default_range}; paper: 60x30, 120x60, 240x60)",
    )
    group.add_argument(
        "--res",
        dest="resolution",
        type=float,
        default=DEFAULT_RESOLUTION_M,
        metavar="M",
        help=f"metres per pixel (default {DEFAULT_RESOLUTION_M})",
    )
    thickness = group.add_mutually_exclusive_group()
    thickness.add_argument(
        "--thickness",
        dest="thickness_px",
        type=int,
        default=DEFAULT_THICKNESS_PX,
        metavar="PX",
        help=f"line thickness in pixels (default {DEFAULT_THICKNESS_PX}, P-MapNet's)",
    )
    thickness.add_argument("--thickness-m", type=float, metavar="M", help="line thickness in metres")


def add_sd_raster_arguments(parser: argparse.ArgumentParser) -> None:
    """--channels and the misalignment augmentation options."""
    group = parser.add_argument_group("SD prior")
    group.add_argument(
        "--channels",
        choices=CHANNEL_MODES,
        default="skeleton",
        help="skeleton (1 plane), category (road/link/special/service), direction (angle classes), "
        "distance (float32 metres to the nearest line)",
    )
    group.add_argument(
        "--noise-xy",
        dest="noise_xy_m",
        type=float,
        default=0.0,
        metavar="M",
        help="std of simulated GPS/OSM position misalignment, metres (default 0)",
    )
    group.add_argument(
        "--noise-yaw",
        dest="noise_yaw_deg",
        type=float,
        default=0.0,
        metavar="DEG",
        help="std of simulated heading misalignment, degrees (default 0)",
    )
    group.add_argument("--seed", type=int, default=0, help="seed of the misalignment noise (default 0)")


def add_sdmap_arguments(parser: argparse.ArgumentParser, multiple: bool = False) -> None:
    """--sdmap STORE (repeatable when ``multiple``) or --city NAME (its default store), --cities FILE."""
    group = parser.add_argument_group("SD map")
    source = group.add_mutually_exclusive_group()
    source.add_argument(
        "--sdmap",
        action="append" if multiple else "store",
        metavar="STORE",
        help="SD-map store from 'sdprior extract'" + (" (repeatable: one per city)" if multiple else ""),
    )
    source.add_argument(
        "--city",
        action="append" if multiple else "store",
        metavar="NAME",
        help="use the city's default store (boston-seaport: built from the embedded data on first use)",
    )
    group.add_argument("--cities", metavar="FILE", help="TOML or JSON file of user-defined cities")


def check_outputs(npy: list[str | None] = (), png: list[str | None] = ()) -> None:
    """Before any work: each output can be written and has the extension of what will be in it."""
    from sdprior.atomicio import check_writable

    for paths, suffix in ((npy, ".npy"), (png, ".png")):
        for path in paths:
            if not path:
                continue
            if Path(path).suffix.lower() != suffix:
                raise RasterOptionError(f"{path}: this output is a {suffix} file; name it *{suffix}")
            check_writable(path)


def canonical_cities(poses: PoseSet, cities_file: str | None = None) -> PoseSet:
    """Replace each row's city by its registry name (aliases such as ``boston`` or ``pit`` resolved,
    empty cells -> ``None``), so that every later lookup compares like with like."""
    from sdprior.cities import load_registry

    registry = load_registry(cities_file)
    names: dict[str, str] = {}
    for city in set(poses.cities) - {None, ""}:
        names[city] = registry.get(city).name
    poses.cities = [names.get(c) if c else None for c in poses.cities]
    return poses


def stores_from_args(args: argparse.Namespace, sample_cities: list[str]) -> dict[str | None, Path]:
    """City -> store path for the options given; with neither --sdmap nor --city, the default stores
    of the samples' own cities (registry names: see :func:`canonical_cities`). Checks that each
    sample's city has a store of that city."""
    from sdprior.cities import get_city
    from sdprior.osm.extract import default_store
    from sdprior.store import read_store_metadata

    def as_list(value: object) -> list[str]:
        if value is None:
            return []
        return list(value) if isinstance(value, list) else [str(value)]

    stores: dict[str | None, Path] = {}
    for path in as_list(args.sdmap):
        if not Path(path).is_file():
            raise RasterOptionError(f"SD-map store not found: {path}")
        city = read_store_metadata(path).get("city")
        stores[city] = Path(path)
    cities = as_list(args.city) or ([] if stores else sample_cities)
    for name in cities:
        city = get_city(name, args.cities)
        stores[city.name] = default_store(city)
    if not stores:
        raise RasterOptionError("no SD map: give --sdmap STORE or --city NAME (the poses do not say their city)")
    known = {c for c in stores if c is not None}
    for city in sample_cities:
        if city and known and city not in known and None not in stores:
            raise RasterOptionError(
                f"the samples are in {city!r} but the SD map is for {', '.join(sorted(known))}; "
                f"give the store of {city!r} (e.g. --city {city})"
            )
    return stores


def rows_by_store(stores: dict[str | None, Path], cities: list[str | None]) -> dict[Path, np.ndarray]:
    """Row indices of the samples each store serves: the store of the sample's city, else the single
    store given (samples without a city). :func:`stores_from_args` has checked the cities match."""
    import numpy as np

    groups: dict[Path, list[int]] = {}
    single = next(iter(stores.values())) if len(stores) == 1 else stores.get(None)
    for row, city in enumerate(cities):
        store = stores.get(city, single) if city is not None else single
        if store is None:
            where = f"is in {city!r}, which has no store" if city else "has no city"
            raise RasterOptionError(f"sample row {row} {where} and several SD maps are in use; give its city")
        groups.setdefault(store, []).append(row)
    return {store: np.asarray(rows, dtype=np.int64) for store, rows in groups.items()}
