"""The extract job: OSM (or an extracted vector file) -> city-frame SD-map store (GeoParquet).

Steps: read the selected highway ways (pyosmium, or geopandas for vector files), drop area=yes ways
and underground ways (tunnel=yes/building_passage or layer < 0) unless ``keep_tunnels``, project to the
city frame through pyproj, keep the ways that intersect the city extent grown by ``margin_m`` and clip
them to that box (cities without a known extent are not clipped), one row per way, write atomically.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import warnings
from collections.abc import Iterable
from importlib import resources
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely

from .. import __version__
from ..atomicio import check_writable
from ..cities import City, get_city
from ..errors import EmptyResultError, InputFileError
from ..settings import DEFAULT_MARGIN_M, DEFAULT_PRESET, default_store_path
from ..store import file_sha256, write_store
from .categories import category_of, resolve_categories
from .osm_reader import OSM_SUFFIXES, RawWays, is_osm_file, read_osm_ways
from .vector_reader import VECTOR_SUFFIXES, is_vector_file, read_vector_ways

UNDERGROUND_TUNNEL_VALUES = ("yes", "building_passage")

EMBEDDED_OSM = {"boston-seaport": "boston-seaport.osm.pbf"}


def embedded_osm_path(city: str) -> Path | None:
    """Path of the OSM extract embedded for ``city`` (package data, or the repo's ``fixtures/osm``)."""
    name = EMBEDDED_OSM.get(city)
    if name is None:
        return None
    packaged = resources.files("sdprior") / "_data" / name
    if packaged.is_file():
        return Path(str(packaged))
    in_repo = Path(__file__).resolve().parents[2] / "fixtures" / "osm" / name
    return in_repo if in_repo.is_file() else None


def _resolve_source(city: City, osm: str | Path | None) -> Path:
    if osm is None:
        embedded = embedded_osm_path(city.name)
        if embedded is None:
            raise InputFileError(
                f"no OSM file given for {city.name!r} and none is embedded; pass --osm FILE with an extract "
                "covering the city (e.g. a .osm.pbf from Geofabrik or BBBike, or an Overpass API export)"
            )
        return embedded
    path = Path(osm)
    if not (is_osm_file(path) or is_vector_file(path)):
        raise InputFileError(f"{path.name}: unknown file type; supported: {', '.join(OSM_SUFFIXES + VECTOR_SUFFIXES)}")
    if not path.is_file():
        raise InputFileError(f"OSM file not found: {path}")
    return path


def config_tag(preset: str, categories: Iterable[str], frame: str, keep_tunnels: bool, margin_m: float) -> str:
    """Short hash naming a non-default extraction configuration (for default store paths)."""
    blob = json.dumps([preset, sorted(categories), frame, keep_tunnels, margin_m]).encode()
    return hashlib.sha256(blob).hexdigest()[:8]


def extract(
    city: str | City,
    osm: str | Path | None = None,
    out: str | Path | None = None,
    preset: str = DEFAULT_PRESET,
    include_service: bool = False,
    include: Iterable[str] = (),
    exclude: Iterable[str] = (),
    margin_m: float = DEFAULT_MARGIN_M,
    frame: str | None = None,
    keep_tunnels: bool = False,
    cities_file: str | Path | None = None,
    write: bool = True,
) -> gpd.GeoDataFrame:
    """Extract the SD map of ``city`` and write it as a GeoParquet store; return the GeoDataFrame.

    ``osm``: .osm.pbf/.osm/.osm.bz2/.osm.gz (pyosmium) or .shp/.geojson/.gpkg/.parquet (geopandas);
    ``None`` uses the embedded extract (boston-seaport only). ``margin_m``: metres added around the
    city extent before clipping. ``frame``: map frame (default: the city's). ``out``: store path
    (default: :func:`sdprior.settings.default_store_path`, with a configuration hash for non-default
    settings). The frame's CRS is set on the result, whose ``attrs["sdprior"]`` holds the metadata.
    """
    city_obj = get_city(city, cities_file) if isinstance(city, str) else city
    frame = frame or city_obj.default_frame
    proj = city_obj.proj_string(frame)  # validates the frame
    categories = resolve_categories(preset, include_service, include, exclude)
    if margin_m < 0 or not np.isfinite(margin_m):
        raise InputFileError(f"--margin must be a non-negative number of metres (got {margin_m})")
    source = _resolve_source(city_obj, osm)
    if out is None:
        default = (preset, include_service, tuple(include), tuple(exclude), frame, keep_tunnels, margin_m) == (
            DEFAULT_PRESET,
            False,
            (),
            (),
            city_obj.default_frame,
            False,
            DEFAULT_MARGIN_M,
        )
        name = (
            city_obj.name
            if default
            else f"{city_obj.name}-{config_tag(preset, categories, frame, keep_tunnels, margin_m)}"
        )
        out = default_store_path(name)
    out = Path(out)
    if write:
        check_writable(out)

    raw = read_osm_ways(source, categories) if is_osm_file(source) else read_vector_ways(source)
    table, dropped = _select(raw, categories, keep_tunnels)
    if len(table) == 0:
        reasons = ", ".join(
            f"{n} {why.replace('_', ' ')}"
            for why, n in (dropped | {"missing_nodes": raw.skipped_missing_nodes}).items()
            if n
        )
        raise EmptyResultError(
            f"{source.name}: no highway way of the selected categories ({preset}) is left"
            + (f" (dropped: {reasons})" if reasons else " in the file")
        )
    geoms = _to_city(table.pop("_geometry").to_numpy(), city_obj, frame)
    clip = city_obj.bounds(margin_m)
    if clip is not None:
        geoms = shapely.clip_by_rect(geoms, *clip)
        inside = ~shapely.is_empty(geoms)
        dropped["outside_extent"] = int((~inside).sum())
        table, geoms = table[inside].reset_index(drop=True), geoms[inside]
    if len(table) == 0:
        raise EmptyResultError(
            f"{source.name}: none of its {sum(dropped.values())} selected ways lies inside {city_obj.name} "
            f"(extent + {margin_m:g} m margin); is this the right city or file?"
        )
    table["length_m"] = shapely.length(geoms)
    gdf = gpd.GeoDataFrame(table, geometry=geoms, crs=city_obj.crs(frame))
    metadata = {
        "city": city_obj.name,
        "dataset": city_obj.dataset,
        "frame": frame,
        "crs": proj,
        "origin": [city_obj.origin_lat, city_obj.origin_lon],
        "source": source.name,
        "source_sha256": file_sha256(source),
        "source_has_tags": raw.has_tags,
        "preset": preset,
        "categories": list(categories),
        "include_service": include_service,
        "keep_tunnels": keep_tunnels,
        "margin_m": margin_m,
        "clip_bounds": list(clip) if clip else None,
        "ways_read": len(raw),
        "dropped": dropped | {"missing_nodes": raw.skipped_missing_nodes},
        "tool": f"sdprior {__version__}",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if raw.skipped_missing_nodes:
        warnings.warn(f"{source.name}: {raw.skipped_missing_nodes} ways skipped (node locations missing from the file)")
    gdf.attrs["sdprior"] = metadata
    gdf.attrs["path"] = str(out)
    if write:
        write_store(gdf, out, metadata)
    return gdf


def _select(raw: RawWays, categories: Iterable[str], keep_tunnels: bool) -> tuple[pd.DataFrame, dict[str, int]]:
    """Tag table of the kept ways (geometry in column ``_geometry``) and counts of dropped ways."""
    t = raw.tags
    table = pd.DataFrame(
        {
            "osm_id": pd.array(raw.osm_id, dtype="Int64"),
            "highway": pd.array(t["highway"], dtype="string"),
            "name": pd.array(t["name"], dtype="string"),
            "oneway": pd.array(t["oneway"], dtype="string"),
            "lanes": pd.array([_leading_int(v) for v in t["lanes"]], dtype="Int16"),
            "layer": pd.array([_leading_int(v) for v in t["layer"]], dtype="Int16"),
            "bridge": pd.array(t["bridge"], dtype="string"),
            "tunnel": pd.array(t["tunnel"], dtype="string"),
            "_area": pd.array(t["area"], dtype="string"),
            "_geometry": raw.geometry,
        }
    )
    dropped: dict[str, int] = {}
    if raw.has_tags:
        keep = table["highway"].isin(list(categories)).to_numpy()
        dropped["category"] = int((~keep).sum())
        table = table[keep]
        table["category"] = pd.array([category_of(h) for h in table["highway"]], dtype="string")
    else:  # untagged source (e.g. P-MapNet's AV2 SD maps): already filtered, every line is a road
        table["category"] = pd.array(["road"] * len(table), dtype="string")
    area = table["_area"].eq("yes").fillna(False).to_numpy(dtype=bool)
    dropped["area"] = int(area.sum())
    table = table[~area]
    if not keep_tunnels:
        underground = (table["tunnel"].isin(UNDERGROUND_TUNNEL_VALUES) | (table["layer"].fillna(0) < 0)).to_numpy(
            dtype=bool
        )
        dropped["underground"] = int(underground.sum())
        table = table[~underground]
    table = table.drop(columns="_area").reset_index(drop=True)
    order = ["osm_id", "highway", "category", "name", "oneway", "lanes", "layer", "bridge", "tunnel", "_geometry"]
    return table[order], dropped


def _leading_int(value: str | None) -> int | None:
    """OSM numeric tags such as lanes=2 or layer=-1; ``None`` for absent or non-numeric values."""
    if value is None:
        return None
    text = value.split(";")[0].strip()
    try:
        number = int(float(text))
    except ValueError:
        return None
    return number if -32768 <= number <= 32767 else None


def _to_city(geoms: np.ndarray, city: City, frame: str) -> np.ndarray:
    """WGS84 geometries -> city frame (metres), vectorised over all coordinates."""

    def project(coords: np.ndarray) -> np.ndarray:
        x, y = city.to_city(coords[:, 0], coords[:, 1], frame)
        return np.column_stack([x, y])

    return shapely.transform(geoms, project)


def default_store(city: str | City, cities_file: str | Path | None = None) -> Path:
    """Path of ``city``'s default store, extracting it from the embedded data on first use.

    Raises :class:`InputFileError` when there is no default store and no embedded data for the city.
    """
    city_obj = get_city(city, cities_file) if isinstance(city, str) else city
    path = default_store_path(city_obj.name)
    if path.is_file():
        return path
    if embedded_osm_path(city_obj.name) is not None:
        extract(city=city_obj, out=path)
        return path
    raise InputFileError(
        f"no SD-map store for {city_obj.name!r} (looked for {path}); build it with "
        f"'sdprior extract --city {city_obj.name} --osm FILE' or pass --sdmap STORE"
    )
