"""The extract job: OSM (or an extracted vector file) -> city-frame SD map, and its store (GeoParquet).

Steps: read the selected highway ways (pyosmium, or geopandas for vector files), check the source
covers the city (:mod:`sdprior.osm.coverage`: a source entirely outside the city's extent plus
``margin_m``, or :data:`~sdprior.settings.COVERAGE_RADIUS_M` around the origin of a city without an
extent, is an error), drop area=yes ways and underground ways (tunnel=yes/building_passage or
layer < 0) unless ``keep_tunnels``, project to the city frame through pyproj, keep the ways that
intersect the city extent grown by ``margin_m`` and clip them to that box (cities without a known
extent are not clipped), one row per way.

:func:`extract` does that and writes nothing; :func:`sdprior.store.write_sdmap_store` writes the result;
:func:`extract_store` is both, with the default store path and the output checks (a ``.parquet`` name,
not the input, writable) before the work. The data directory's stores of a city are
``<city>.parquet`` (default options) and ``<city>-<config hash>.parquet`` (:func:`data_dir_stores`;
:func:`sdprior.routing.city_store` picks one for ``--city``).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import re
import warnings
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

import numpy as np
import shapely

from .. import __version__
from ..atomicio import check_outputs
from ..cities import City, get_city
from ..errors import EmptyResultError, InputFileError, OutputError
from ..grid import non_negative_float
from ..settings import DEFAULT_MARGIN_M, DEFAULT_PRESET, default_store_path
from ..store import SDMap, file_sha256, read_store_metadata, write_sdmap_store
from .categories import PRESETS, category_of, resolve_categories
from .coverage import check_coverage, lonlat_bounds
from .osm_reader import OSM_CONTENT, OSM_SUFFIXES, RawWays, is_osm_file, read_osm_ways, sniff_osm_content
from .vector_reader import VECTOR_SUFFIXES, is_vector_file, read_vector_ways

if TYPE_CHECKING:
    import pandas as pd
    from typing_extensions import Unpack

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
    if path.is_dir():
        raise InputFileError(f"{path}: is a directory; pass --osm FILE with an OSM or vector file")
    if not (is_osm_file(path) or is_vector_file(path)):
        raise InputFileError(f"{path.name}: unknown file type; supported: {', '.join(OSM_SUFFIXES + VECTOR_SUFFIXES)}")
    if not path.is_file():
        raise InputFileError(f"OSM file not found: {path}")
    if is_vector_file(path) and not is_osm_file(path):
        _refuse_misnamed_osm(path)
    return path


_VECTOR_FORMAT = {".shp": "a shapefile", ".gpkg": "a GeoPackage", ".parquet": "GeoParquet", ".geoparquet": "GeoParquet"}


def _refuse_misnamed_osm(path: Path) -> None:
    """An OSM file under a vector file's name is refused, naming what it is and the name that reads it: the
    vector reader (GDAL) would open it with its own OSM driver, warn about its layers and find no road in the
    default one. The content decides, before any reader sees the file."""
    found = sniff_osm_content(path)
    if found is None:
        return
    what, suffix = OSM_CONTENT[found]
    stem = path.name[: -len(path.suffix)]
    stem = stem[:-4] if stem.lower().endswith(".osm") else stem
    claimed = _VECTOR_FORMAT.get(path.suffix.lower(), "GeoJSON")
    raise InputFileError(
        f"{path.name}: this is {what}, not {claimed}; rename it to {stem}{suffix} "
        f"(OSM files are read by their extension: {', '.join(OSM_SUFFIXES)})"
    )


def config_tag(preset: str, categories: Iterable[str], frame: str, keep_tunnels: bool, margin_m: float) -> str:
    """Short hash naming a non-default extraction configuration (for default store paths)."""
    blob = json.dumps([preset, sorted(categories), frame, keep_tunnels, margin_m]).encode()
    return hashlib.sha256(blob).hexdigest()[:8]


class _Job:
    """A checked extraction request: city, frame, highway values, source file (validated in this order)."""

    def __init__(
        self,
        city: str | City,
        osm: str | Path | None = None,
        *,
        preset: str = DEFAULT_PRESET,
        include_service: bool = False,
        include: Iterable[str] = (),
        exclude: Iterable[str] = (),
        margin_m: float = DEFAULT_MARGIN_M,
        frame: str | None = None,
        keep_tunnels: bool = False,
        cities_file: str | Path | None = None,
    ) -> None:
        self.city = get_city(city, cities_file) if isinstance(city, str) else city
        self.frame = frame or self.city.default_frame
        self.proj = self.city.proj_string(self.frame)  # validates the frame
        self.include, self.exclude = tuple(include), tuple(exclude)
        self.categories = resolve_categories(preset, include_service, self.include, self.exclude)
        self.margin_m = non_negative_float("margin_m", margin_m)  # metres
        self.source = _resolve_source(self.city, osm)
        self.preset, self.include_service, self.keep_tunnels = preset, include_service, keep_tunnels

    def default_path(self) -> Path:
        """``<data dir>/sdmaps/<city>.parquet`` when the selection, frame, tunnels and margin are the
        defaults' (whatever preset/include/exclude spelled them), else ``<city>-<config hash>.parquet``."""
        default = (self.categories, self.frame, self.keep_tunnels, self.margin_m) == (
            resolve_categories(DEFAULT_PRESET),
            self.city.default_frame,
            False,
            DEFAULT_MARGIN_M,
        )
        if default:
            return default_store_path(self.city.name)
        tag = config_tag(self.preset, self.categories, self.frame, self.keep_tunnels, self.margin_m)
        return default_store_path(f"{self.city.name}-{tag}")

    def run(self) -> SDMap:
        """Read, select, project and clip: the SD map (nothing written)."""
        import geopandas as gpd

        city, frame, source = self.city, self.frame, self.source
        raw = read_osm_ways(source, self.categories) if is_osm_file(source) else read_vector_ways(source)
        check_coverage(city, frame, self.margin_m, lonlat_bounds(raw.geometry), source.name, len(raw))
        table, dropped = _select(raw, self.categories, self.keep_tunnels)
        if len(table) == 0:
            reasons = ", ".join(
                f"{n} {why.replace('_', ' ')}"
                for why, n in (dropped | {"missing_nodes": raw.skipped_missing_nodes}).items()
                if n
            )
            raise EmptyResultError(
                f"{source.name}: no highway way of the selected categories ({self.preset}) is left"
                + (f" (dropped: {reasons})" if reasons else " in the file")
            )
        geoms = _to_city(table.pop("_geometry").to_numpy(), city, frame)
        clip = city.bounds(self.margin_m)
        if clip is not None:
            geoms = shapely.clip_by_rect(geoms, *clip)
            inside = ~shapely.is_empty(geoms)
            dropped["outside_extent"] = int((~inside).sum())
            table, geoms = table[inside].reset_index(drop=True), geoms[inside]
        if len(table) == 0:
            raise EmptyResultError(
                f"{source.name}: none of its {sum(dropped.values())} selected ways lies inside {city.name} "
                f"(extent + {self.margin_m:g} m margin); is this the right city or file?"
            )
        table["length_m"] = shapely.length(geoms)
        gdf = gpd.GeoDataFrame(table, geometry=geoms, crs=city.crs(frame))
        metadata = {
            "city": city.name,
            "dataset": city.dataset,
            "frame": frame,
            "crs": self.proj,
            "origin": [city.origin_lat, city.origin_lon],
            "source": source.name,
            "source_sha256": file_sha256(source),
            "source_has_tags": raw.has_tags,
            "preset": self.preset,
            "categories": list(self.categories),
            "include_service": self.include_service,
            "keep_tunnels": self.keep_tunnels,
            "margin_m": self.margin_m,
            "clip_bounds": list(clip) if clip else None,
            "ways_read": len(raw),
            "dropped": dropped | {"missing_nodes": raw.skipped_missing_nodes},
            "tool": f"sdprior {__version__}",
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        if raw.skipped_missing_nodes:
            warnings.warn(
                f"{source.name}: {raw.skipped_missing_nodes} ways skipped (node locations missing from the file)",
                stacklevel=3,
            )
        return SDMap.from_gdf(gdf, metadata)


class ExtractOptions(TypedDict, total=False):
    """The keyword arguments of :func:`extract` and :func:`extract_store` (defaults in brackets).

    ``preset`` [:data:`~sdprior.settings.DEFAULT_PRESET`], ``include_service`` [False], ``include`` [()],
    ``exclude`` [()]: the highway values kept (:func:`~sdprior.osm.categories.resolve_categories`);
    ``margin_m`` [:data:`~sdprior.settings.DEFAULT_MARGIN_M`]: metres added around the city extent
    before clipping; ``frame`` [None: the city's]: map frame; ``keep_tunnels`` [False]: keep underground
    ways; ``cities_file`` [None]: TOML or JSON file of user-defined cities.
    """

    preset: str
    include_service: bool
    include: Iterable[str]
    exclude: Iterable[str]
    margin_m: float
    frame: str | None
    keep_tunnels: bool
    cities_file: str | Path | None


def extract(city: str | City, osm: str | Path | None = None, **options: Unpack[ExtractOptions]) -> SDMap:
    """The SD map of ``city`` from an OSM or vector file, in the city frame; writes nothing.

    ``osm``: .osm.pbf/.osm/.osm.bz2/.osm.gz (pyosmium) or .shp/.geojson/.gpkg/.parquet (geopandas);
    ``None`` uses the embedded extract (boston-seaport only). ``options``: :class:`ExtractOptions`
    (highway values, margin, frame, tunnels). The result's ``metadata`` is what the store records;
    :func:`sdprior.store.write_sdmap_store` writes it.
    """
    return _Job(city, osm, **options).run()


def extract_store(
    city: str | City,
    osm: str | Path | None = None,
    out: str | Path | None = None,
    **options: Unpack[ExtractOptions],
) -> SDMap:
    """:func:`extract` then :func:`~sdprior.store.write_sdmap_store` to ``out``; returns the written map.

    ``out`` defaults to :func:`sdprior.settings.default_store_path` of the city, with a configuration
    hash for non-default options. The arguments and the output's writability are checked before the
    (possibly long) extraction; the file is written atomically.
    """
    job = _Job(city, osm, **options)
    target = job.default_path() if out is None else Path(out)
    check_store_target(target, job.source)
    return write_sdmap_store(job.run(), target)


#: file name endings of an SD-map store (GeoParquet)
STORE_SUFFIXES = (".parquet", ".geoparquet")


def check_store_target(target: Path, source: Path | None = None) -> None:
    """Fail before any work when ``target`` cannot be a new store: a directory, not a ``.parquet`` name,
    the very file ``source`` is (the input would be overwritten while read), or not writable
    (:func:`sdprior.atomicio.check_outputs`, which also removes what a killed earlier write left)."""
    if target.is_dir():
        raise OutputError(f"cannot write {target}: it is a directory; give a file name ending in .parquet")
    check_outputs({"the SD-map store": (target, STORE_SUFFIXES)}, {"--osm": source})


def _select(raw: RawWays, categories: Iterable[str], keep_tunnels: bool) -> tuple[pd.DataFrame, dict[str, int]]:
    """Tag table of the kept ways (geometry in column ``_geometry``) and counts of dropped ways."""
    import pandas as pd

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


def data_dir_stores(city: str | City, cities_file: str | Path | None = None) -> tuple[Path | None, list[Path]]:
    """The stores of ``city`` in the data directory: (its default-options store or ``None``, the stores
    extracted with other options, ``<city>-<config hash>.parquet`` recording that city, sorted by name)."""
    city_obj = get_city(city, cities_file) if isinstance(city, str) else city
    default = default_store_path(city_obj.name)
    pattern = re.compile(re.escape(city_obj.name) + r"-[0-9a-f]{8}\.parquet")
    others: list[Path] = []
    if default.parent.is_dir():
        for path in sorted(default.parent.iterdir()):
            if pattern.fullmatch(path.name) and path.is_file() and _store_city(path) == city_obj.name:
                others.append(path)
    return (default if default.is_file() else None), others


def _store_city(path: Path) -> str | None:
    try:
        return read_store_metadata(path).get("city")
    except InputFileError:  # not a store (a stray file): never chosen
        return None


def describe_options(metadata: dict[str, object], city: str | City | None = None) -> str:
    """The ``sdprior extract`` options a store's metadata records, as flags (``--include-service --margin
    100``); ``default options`` when they are all the defaults."""
    city_obj = get_city(city) if isinstance(city, str) else city
    preset = str(metadata.get("preset", DEFAULT_PRESET))
    flags = [] if preset == DEFAULT_PRESET else [f"--preset {preset}"]
    include_service = bool(metadata.get("include_service", False))
    if include_service:
        flags.append("--include-service")
    recorded = metadata.get("categories")
    if isinstance(recorded, list) and preset in PRESETS:
        base = set(resolve_categories(preset, include_service))
        added, removed = sorted(set(map(str, recorded)) - base), sorted(base - set(map(str, recorded)))
        flags += [f"--include {','.join(added)}"] if added else []
        flags += [f"--exclude {','.join(removed)}"] if removed else []
    margin = metadata.get("margin_m", DEFAULT_MARGIN_M)
    if isinstance(margin, (int, float)) and margin != DEFAULT_MARGIN_M:
        flags.append(f"--margin {margin:g}")
    frame = metadata.get("frame")
    if city_obj is not None and frame is not None and frame != city_obj.default_frame:
        flags.append(f"--frame {frame}")
    if metadata.get("keep_tunnels"):
        flags.append("--keep-tunnels")
    return " ".join(flags) or "default options"


def default_store(city: str | City, cities_file: str | Path | None = None) -> Path:
    """Path of ``city``'s default store, extracting it from the embedded data on first use.

    Raises :class:`InputFileError` when there is no default store and no embedded data for the city.
    """
    city_obj = get_city(city, cities_file) if isinstance(city, str) else city
    path = default_store_path(city_obj.name)
    if path.is_file():
        return path
    if embedded_osm_path(city_obj.name) is not None:
        extract_store(city_obj, out=path)
        return path
    raise InputFileError(
        f"no SD-map store for {city_obj.name!r} (looked for {path}); build it with "
        f"'sdprior extract --city {city_obj.name} --osm FILE' or pass --sdmap STORE"
    )
