"""SD-map store: one GeoParquet file per extraction, in a city frame, with sdprior metadata.

Columns: ``osm_id`` (int64, null when the source has none), ``highway``, ``category``
(road/link/special/service), ``name``, ``oneway``, ``lanes``, ``layer``, ``bridge``, ``tunnel``,
``length_m`` and ``geometry`` (LineString, city-frame metres, the city's CRS set). The file's key-value
metadata ``sdprior`` holds a JSON object: city, dataset, frame and its PROJ definition, source file
name and sha256, preset and categories, margin, clip box, tool version and creation time.

:class:`SDMap` is the in-memory value (a frozen dataclass: geometries, attribute table, metadata, CRS);
:func:`load_sdmap` reads a store with pyarrow and shapely only and refuses, with a message saying what
it is and how to make a store, any file that is not one (other Parquet or GeoParquet files, non-line
geometries, missing ``sdprior`` metadata or columns); :func:`write_sdmap_store` writes one atomically.
geopandas is imported only where a GeoDataFrame is asked for (:attr:`SDMap.gdf`, writing).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import shapely

from .atomicio import AtomicOutputs
from .errors import ConfigError, InputFileError, first_line

if TYPE_CHECKING:
    import geopandas as gpd
    import pyarrow as pa
    import pyproj

METADATA_KEY = b"sdprior"

COLUMNS = ("osm_id", "highway", "category", "name", "oneway", "lanes", "layer", "bridge", "tunnel", "length_m")

#: CRS of a GeoParquet geometry column whose metadata names none (GeoParquet 1.x default)
_GEOPARQUET_DEFAULT_CRS = "OGC:CRS84"


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True, eq=False)
class SDMap:
    """An SD map in a city frame, ready for rasterisation: a value (frozen; hashed and compared by identity).

    ``geometry`` holds one shapely geometry per way (city-frame metres, x east, y north), ``attributes``
    the per-way columns (a pyarrow table: ``highway``, ``category``, ``osm_id``, ``length_m``...),
    ``metadata`` the store's ``sdprior`` object, ``crs`` the frame's CRS (PROJJSON or any text pyproj
    reads; ``None`` if unknown), ``path``/``sha256`` the store file it was read from (``None`` in memory).

    ``lines`` lists each LineString part as a (K, 2) float64 array; ``line_category``, ``line_highway``
    and ``line_row`` give, per entry of ``lines``, its category, highway value and way row. Use
    :func:`dataclasses.replace` or :meth:`transformed` for a changed copy; do not mutate ``metadata``.
    """

    geometry: np.ndarray
    attributes: pa.Table
    metadata: dict[str, Any] = field(default_factory=dict)
    crs: str | None = None
    path: Path | None = None
    sha256: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.geometry, np.ndarray):
            raise TypeError(
                "SDMap(geometry, attributes, ...) takes an array of shapely geometries and a pyarrow table; "
                "use SDMap.from_gdf(gdf, metadata) for a GeoDataFrame"
            )
        if self.attributes.num_rows != len(self.geometry):
            raise ConfigError(
                f"attributes: {self.attributes.num_rows} rows for {len(self.geometry)} geometries; need one per way"
            )

    # -- construction ------------------------------------------------------------------------------

    @classmethod
    def from_gdf(
        cls,
        gdf: gpd.GeoDataFrame,
        metadata: dict[str, Any] | None = None,
        path: Path | None = None,
        sha256: str | None = None,
    ) -> SDMap:
        """The SD map of a GeoDataFrame (one row per way, city-frame geometries; its data is copied)."""
        import pandas as pd
        import pyarrow as pa

        frame = pd.DataFrame(gdf.drop(columns=gdf.geometry.name))
        frame.attrs = {}
        attributes = pa.Table.from_pandas(frame, preserve_index=False)
        crs = gdf.crs.to_json() if gdf.crs is not None else None
        geometry = np.asarray(gdf.geometry.values, dtype=object)
        return cls(geometry, _with_defaults(attributes), dict(metadata or {}), crs, path, sha256)

    @classmethod
    def from_lines(
        cls,
        lines: Sequence[npt.ArrayLike],
        categories: Sequence[str] | None = None,
        city: str = "custom",
        crs: str | pyproj.CRS | None = None,
        clip_bounds: tuple[float, float, float, float] | None = None,
    ) -> SDMap:
        """Build an in-memory SD map from city-frame (K, 2) coordinate arrays (for tests and hand-made maps)."""
        import pyarrow as pa

        geometry = np.empty(len(lines), dtype=object)
        geometry[:] = [shapely.linestrings(np.asarray(line, dtype=float)) for line in lines]
        cats = list(categories) if categories is not None else ["road"] * len(geometry)
        attributes = pa.table(
            {
                "highway": pa.array([None] * len(geometry), type=pa.string()),
                "category": pa.array(cats, type=pa.string()),
                "length_m": pa.array(shapely.length(geometry), type=pa.float64()),
            }
        )
        metadata = {"city": city, "clip_bounds": list(clip_bounds) if clip_bounds else None}
        return cls(geometry, attributes, metadata, _crs_text(crs))

    def transformed(self, fn: Callable[[np.ndarray], np.ndarray], metadata: dict[str, Any] | None = None) -> SDMap:
        """A copy with every coordinate mapped by ``fn`` ((N, 2) -> (N, 2) metres) and ``length_m`` updated;
        ``metadata`` replaces the metadata (default: a copy of it). Not tied to a store file."""
        geometry = shapely.transform(self.geometry, fn)
        attributes = self.attributes
        if "length_m" in attributes.column_names:
            import pyarrow as pa

            at = attributes.column_names.index("length_m")
            attributes = attributes.set_column(at, "length_m", pa.array(shapely.length(geometry), type=pa.float64()))
        new_metadata = dict(self.metadata) if metadata is None else metadata
        return replace(self, geometry=geometry, attributes=attributes, metadata=new_metadata, path=None, sha256=None)

    # -- views -------------------------------------------------------------------------------------

    @cached_property
    def gdf(self) -> gpd.GeoDataFrame:
        """The map as a GeoDataFrame (one row per way; built on first use, imports geopandas)."""
        import geopandas as gpd

        frame = self.attributes.to_pandas()
        gdf = gpd.GeoDataFrame(frame, geometry=self.geometry, crs=self.crs)
        gdf.attrs = {"sdprior": dict(self.metadata)} | ({"path": str(self.path)} if self.path else {})
        return gdf

    def column(self, name: str) -> np.ndarray:
        """One attribute column as a (ways,) array: numbers as int64/float64 (nulls NaN), others as objects
        (nulls ``None``)."""
        return _column_array(self.attributes.column(name))

    @property
    def city(self) -> str | None:
        """City name recorded at extraction (``None`` if unknown)."""
        return self.metadata.get("city")

    @property
    def clip_bounds(self) -> tuple[float, float, float, float] | None:
        """(xmin, ymin, xmax, ymax) city-frame box the store was clipped to; ``None`` if not clipped."""
        box = self.metadata.get("clip_bounds")
        return (float(box[0]), float(box[1]), float(box[2]), float(box[3])) if box else None

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the geometries, city-frame metres (NaN for an empty map)."""
        xmin, ymin, xmax, ymax = (float(v) for v in shapely.total_bounds(self.geometry))
        return xmin, ymin, xmax, ymax

    @cached_property
    def _parts(self) -> tuple[list[np.ndarray], np.ndarray]:
        parts, index = shapely.get_parts(self.geometry, return_index=True)
        keep = (shapely.get_type_id(parts) == 1) & (shapely.get_num_coordinates(parts) >= 2)  # real lines
        parts, index = parts[keep], index[keep]
        coords = shapely.get_coordinates(parts)
        bounds = np.cumsum(shapely.get_num_coordinates(parts))[:-1]
        return (np.split(coords, bounds) if len(parts) else []), index

    @property
    def lines(self) -> list[np.ndarray]:
        """Each LineString part as a (K, 2) float64 array (x east, y north, metres)."""
        return self._parts[0]

    @property
    def line_row(self) -> np.ndarray:
        """Row (way) each entry of ``lines`` comes from."""
        return self._parts[1]

    @cached_property
    def line_category(self) -> np.ndarray:
        """Category (road/link/special/service) of each entry of ``lines``."""
        return np.asarray(self.column("category"), dtype=object)[self.line_row]

    @cached_property
    def line_highway(self) -> np.ndarray:
        """Highway value of each entry of ``lines`` (``None`` where the source had no tags)."""
        return np.asarray(self.column("highway"), dtype=object)[self.line_row]

    def __len__(self) -> int:
        return len(self.geometry)

    def __repr__(self) -> str:
        where = f", path={str(self.path)!r}" if self.path else ""
        return f"SDMap({self.city!r}, {len(self)} ways{where})"

    # -- serialisation -----------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Way count and kilometres per highway value and per category, bounds, CRS and metadata (JSON-friendly)."""
        if "length_m" in self.attributes.column_names:
            length = np.asarray(self.column("length_m"), dtype=float)
        else:
            length = shapely.length(self.geometry)
        km = length / 1000.0

        def per(column: str) -> dict[str, dict[str, float]]:
            keys = np.array(["(none)" if _is_null(v) else str(v) for v in self.column(column)], dtype=object)
            names, inverse = np.unique(keys, return_inverse=True)
            counts = np.bincount(inverse, minlength=len(names))
            sums = np.bincount(inverse, weights=km, minlength=len(names))
            return {
                str(k): {"ways": int(n), "km": round(float(s), 4)} for k, n, s in zip(names, counts, sums, strict=True)
            }

        return {
            "path": str(self.path) if self.path else None,
            "ways": len(self),
            "km": round(float(km.sum()), 4),
            "bounds": [round(v, 3) for v in self.bounds] if len(self) else None,
            "crs": _crs_string(self.crs),
            "by_highway": per("highway"),
            "by_category": per("category"),
            "metadata": dict(self.metadata),
        }


def _column_array(column: pa.ChunkedArray) -> np.ndarray:
    """A pyarrow column as numpy, through Python values: pyarrow's own ``to_numpy`` imports pandas."""
    import pyarrow as pa

    values = column.to_pylist()
    if pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
        if column.null_count:
            return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        return np.array(values, dtype=np.int64 if pa.types.is_integer(column.type) else np.float64)
    array = np.empty(len(values), dtype=object)
    array[:] = values
    return array


def _is_null(value: object) -> bool:
    return value is None or (isinstance(value, float) and np.isnan(value))


def _crs_text(crs: str | pyproj.CRS | None) -> str | None:
    if crs is None or isinstance(crs, str):
        return crs
    return crs.to_json()


def _crs_string(crs: str | None) -> str | None:
    """The CRS as pyproj writes it (an authority code such as ``EPSG:32617`` where it has one)."""
    if crs is None:
        return None
    import pyproj

    return pyproj.CRS.from_user_input(crs).to_string()


def _with_defaults(attributes: pa.Table) -> pa.Table:
    """``category`` (``road``) and ``highway`` (null) columns added where a foreign store lacks them."""
    import pyarrow as pa

    n = attributes.num_rows
    if "category" not in attributes.column_names:
        attributes = attributes.append_column("category", pa.array(["road"] * n, type=pa.string()))
    if "highway" not in attributes.column_names:
        attributes = attributes.append_column("highway", pa.nulls(n, type=pa.string()))
    return attributes


# -- reading and writing ---------------------------------------------------------------------------

#: how a user makes a store (the end of every "not a store" message)
_MAKE_ONE = "an SD-map store is the GeoParquet file 'sdprior extract --city NAME --osm FILE' writes"

#: columns every store has (``write_sdmap_store`` of any :class:`SDMap` writes them)
REQUIRED_COLUMNS = ("highway", "category")

#: GeoParquet geometry types a store may hold (its ways)
LINE_TYPES = ("LineString", "MultiLineString", "LineString Z", "MultiLineString Z")


def _not_a_store(path: Path, what: str, source: bool = False) -> InputFileError:
    """The error for a file that is not a store; ``source``: it can be extracted from (lines, an OSM file)."""
    from .osm.osm_reader import is_osm_file

    if source or is_osm_file(path) or path.suffix.lower() in (".geojson", ".shp", ".gpkg"):
        hint = f"make one from it with 'sdprior extract --city NAME --osm {path}'"
    else:
        hint = _MAKE_ONE
    return InputFileError(f"{path}: {what}, not an SD-map store; {hint}")


def _check_store_schema(path: Path, schema_meta: dict[bytes, bytes], names: Sequence[str]) -> dict[str, Any]:
    """The ``sdprior`` metadata of a store's schema, after checking it is a store: GeoParquet ``geo``
    metadata, the ``sdprior`` object, the :data:`REQUIRED_COLUMNS`, line geometries (where declared)."""
    try:
        geo = json.loads(schema_meta[b"geo"]) if b"geo" in schema_meta else None
        column = geo["columns"][geo["primary_column"]] if geo is not None else None
    except (ValueError, KeyError, TypeError):
        raise _not_a_store(path, "a Parquet file with corrupt GeoParquet 'geo' metadata") from None
    if column is None:
        raise _not_a_store(
            path, f"a Parquet table ({', '.join(names[:5])}{', ...' if len(names) > 5 else ''}) without geometry"
        )
    types = [str(t) for t in column.get("geometry_types") or []]
    kind = f"a GeoParquet file of {'/'.join(types)} geometries" if types else "a GeoParquet file"
    bad_types = [t for t in types if t not in LINE_TYPES]
    if bad_types:
        raise _not_a_store(path, f"{kind} (a store holds lines)")
    if METADATA_KEY not in schema_meta:
        raise _not_a_store(path, f"{kind} without sdprior metadata", source=True)
    try:
        metadata = json.loads(schema_meta[METADATA_KEY])
    except ValueError:
        metadata = None
    if not isinstance(metadata, dict):
        raise _not_a_store(path, f"{kind} whose sdprior metadata is corrupt")
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise _not_a_store(path, f"{kind} without the column(s) {', '.join(missing)}")
    return metadata


def _check_path(path: Path) -> None:
    if path.is_dir():
        raise InputFileError(f"{path}: is a directory, not an SD-map store; {_MAKE_ONE}")
    if not path.is_file():
        raise InputFileError(f"SD-map store not found: {path}")


def _unreadable(path: Path, exc: BaseException) -> InputFileError:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
            fh.seek(max(0, path.stat().st_size - 4))
            tail = fh.read(4)
    except OSError:
        head = tail = b""
    if head != b"PAR1":
        return _not_a_store(path, "not a Parquet file")
    what = "a truncated Parquet file" if tail != b"PAR1" else f"a corrupt Parquet file ({first_line(exc)})"
    return InputFileError(f"{path}: {what}; if it was a store, extract it again ({_MAKE_ONE})")


def read_store_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``sdprior`` metadata object of a store, read from its schema only (cheap).

    Raises :class:`InputFileError` for a missing file and for anything that is not an SD-map store (not
    Parquet, no geometry, no ``sdprior`` metadata, missing columns, non-line geometry types).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    _check_path(path)
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises several types for foreign or corrupt files
        raise _unreadable(path, exc) from None
    return _check_store_schema(path, schema.metadata or {}, schema.names)


def load_sdmap(path: str | os.PathLike[str]) -> SDMap:
    """Open an SD-map store (GeoParquet) written by ``sdprior extract`` or :func:`write_sdmap_store`.

    WKB-encoded stores are decoded with pyarrow + shapely (no geopandas); other GeoParquet encodings go
    through geopandas. Anything else (another Parquet or GeoParquet file, points, a corrupt file) raises
    :class:`InputFileError` saying what it is and how to make a store.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    _check_path(path)
    try:
        with pq.ParquetFile(path) as parquet:  # not pq.read_table: its dataset layer imports pandas
            schema = parquet.schema_arrow
            metadata = _check_store_schema(path, schema.metadata or {}, schema.names)
            table = parquet.read()
    except InputFileError:
        raise
    except Exception as exc:  # pyarrow raises many types for foreign or corrupt files
        raise _unreadable(path, exc) from None
    schema_meta = table.schema.metadata or {}
    geo = json.loads(schema_meta[b"geo"])
    name = geo["primary_column"]
    column = geo["columns"][name]
    if column.get("encoding", "WKB").upper() != "WKB":  # geoarrow-native encodings: let geopandas decode them
        return _load_with_geopandas(path, metadata)
    try:
        geometry = np.asarray(shapely.from_wkb(_column_array(table.column(name))), dtype=object)
    except Exception as exc:  # shapely.errors.GEOSException and friends for corrupt WKB
        raise _not_a_store(path, f"a GeoParquet file with unreadable geometries ({first_line(exc)})") from None
    _check_lines(path, geometry)
    crs = column.get("crs", _GEOPARQUET_DEFAULT_CRS)
    crs_text = json.dumps(crs) if isinstance(crs, dict) else crs
    attributes = table.drop_columns([name])
    return SDMap(geometry, _with_defaults(attributes), metadata, crs_text, path, file_sha256(path))


def _check_lines(path: Path, geometry: np.ndarray) -> None:
    """Every geometry is a (Multi)LineString (GeoParquet files need not declare their types)."""
    kinds = shapely.get_type_id(geometry)
    bad = ~np.isin(kinds, (1, 5))
    if bad.any():
        names = sorted({"null" if g is None else g.geom_type for g in geometry[bad]})
        raise _not_a_store(
            path, f"a GeoParquet file with {int(bad.sum())} {'/'.join(names)} geometries (a store holds lines)"
        )


def _load_with_geopandas(path: Path, metadata: dict[str, Any]) -> SDMap:
    import geopandas as gpd

    try:
        gdf = gpd.read_parquet(path)
    except Exception as exc:  # geopandas/pyarrow raise many types for corrupt files
        raise _unreadable(path, exc) from None
    _check_lines(path, np.asarray(gdf.geometry.values, dtype=object))
    return SDMap.from_gdf(gdf, metadata, path, file_sha256(path))


def write_sdmap_store(sdmap: SDMap, path: str | os.PathLike[str]) -> SDMap:
    """Write ``sdmap`` as a GeoParquet store at ``path``, atomically; return it as read back (path, sha256 set).

    geopandas writes the GeoParquet ``geo`` metadata; pyarrow then adds ``sdmap.metadata`` under the
    ``sdprior`` key of the same schema (geopandas' writer has no hook for extra file metadata, hence
    the second, cheap pass). The file is staged by :class:`~sdprior.atomicio.AtomicOutputs`, which also
    removes what a killed earlier write of ``path`` left beside it.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    metadata = dict(sdmap.metadata)
    gdf = sdmap.gdf.copy(deep=False)
    gdf.attrs = {"sdprior": metadata}
    with AtomicOutputs([path]) as staged:
        tmp = staged[path]
        gdf.to_parquet(tmp, index=False)
        table = pq.read_table(tmp)
        merged = dict(table.schema.metadata or {})
        merged[METADATA_KEY] = json.dumps(metadata, sort_keys=True).encode("utf-8")
        pq.write_table(table.replace_schema_metadata(merged), tmp)
    return replace(sdmap, metadata=metadata, path=path, sha256=file_sha256(path))
