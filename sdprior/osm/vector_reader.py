"""Read already-extracted road vector files (.shp, .geojson, .gpkg, GeoParquet) with geopandas.

Column conventions understood (first match wins):

- highway value: ``highway``, ``type`` (P-MapNet's shapefiles), ``fclass`` (Geofabrik shapefiles);
  without any of them the file has no tags and every line is a road (e.g. P-MapNet's AV2 SD maps).
- ``osm_id`` (integer or numeric string; otherwise null), ``name``, ``oneway``, ``lanes``, ``layer``,
  ``bridge``, ``tunnel``, ``area``. Flag encodings are normalised to OSM tag values: ``1``/``T``/``True``
  -> ``yes``; ``0``/``F``/``False`` -> absent (for ``oneway``: ``no``); Geofabrik's ``oneway`` codes
  ``F``/``T``/``B`` -> ``yes``/``-1``/``no``.

Files without a CRS are taken as WGS84 longitude/latitude (GeoJSON always is).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import shapely

from ..errors import FrameError, InputFileError, first_line
from .osm_reader import WAY_TAGS, RawWays

if TYPE_CHECKING:
    import pandas as pd

VECTOR_SUFFIXES = (".shp", ".geojson", ".json", ".gpkg", ".parquet", ".geoparquet")

_HIGHWAY_COLUMNS = ("highway", "type", "fclass")


def is_vector_file(path: Path) -> bool:
    """True for the vector formats read through geopandas."""
    return path.suffix.lower() in VECTOR_SUFFIXES


def read_vector_ways(path: str | Path) -> RawWays:
    """Line features of a vector file as WGS84 geometries plus normalised tag columns."""
    import geopandas as gpd

    path = Path(path)
    try:
        if path.suffix.lower() in (".parquet", ".geoparquet"):
            gdf = gpd.read_parquet(path)
        else:
            gdf = gpd.read_file(path)
    except Exception as exc:  # pyogrio/pyarrow raise many error types for corrupt files
        raise InputFileError(f"cannot read {path.name}: {first_line(exc)}") from None
    if gdf.crs is None:
        gdf = gdf.set_crs("EPSG:4326")
    elif not gdf.crs.equals("EPSG:4326"):
        gdf = gdf.to_crs("EPSG:4326")
    geoms = np.asarray(gdf.geometry.values, dtype=object)
    is_line = np.isin(shapely.get_type_id(geoms), (1, 5))  # LineString, MultiLineString
    if len(geoms) and not is_line.any():
        kinds = sorted({"null" if g is None else g.geom_type for g in geoms})
        raise InputFileError(
            f"{path.name}: no line among its {len(geoms)} features ({'/'.join(kinds)}); roads must be "
            "LineStrings or MultiLineStrings"
        )
    gdf, geoms = gdf[is_line], geoms[is_line]
    _check_lonlat_range(geoms, path)
    columns = {c.lower(): c for c in gdf.columns}
    out = RawWays(has_tags=any(c in columns for c in _HIGHWAY_COLUMNS))
    out.geometry = geoms
    out.osm_id = _osm_ids(gdf[columns["osm_id"]] if "osm_id" in columns else None, len(gdf))
    highway_col = next((columns[c] for c in _HIGHWAY_COLUMNS if c in columns), None)
    for key in WAY_TAGS:
        source = highway_col if key == "highway" else columns.get(key)
        values = gdf[source].tolist() if source is not None else [None] * len(gdf)
        out.tags[key] = [_normalise(key, v) for v in values]
    return out


def _check_lonlat_range(geoms: np.ndarray, path: Path) -> None:
    if len(geoms) == 0:
        return
    xmin, ymin, xmax, ymax = shapely.total_bounds(geoms)
    if not (np.isfinite([xmin, ymin, xmax, ymax]).all() and -180 <= xmin <= xmax <= 180 and -90 <= ymin <= ymax <= 90):
        raise FrameError(
            f"{path.name}: coordinates out of range for WGS84 (bounds {xmin:.6g}, {ymin:.6g}, {xmax:.6g}, {ymax:.6g}); "
            "is its CRS declared correctly?"
        )


def _osm_ids(column: pd.Series | None, n: int) -> list[int | None]:
    import pandas as pd

    if column is None:
        return [None] * n
    numeric = pd.to_numeric(column, errors="coerce")
    return [int(v) if pd.notna(v) else None for v in numeric]


def _normalise(key: str, value: object) -> str | None:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return None
    if key == "oneway":
        text = str(value).strip()
        return {"1": "yes", "0": "no", "F": "yes", "T": "-1", "B": "no", "True": "yes", "False": "no"}.get(
            text, text or None
        )
    if key in ("bridge", "tunnel", "area"):
        text = str(value).strip()
        if text in ("0", "F", "False", "no", ""):
            return None
        return "yes" if text in ("1", "T", "True") else text
    if key in ("lanes", "layer") and isinstance(value, (int, float, np.integer, np.floating)):
        return str(int(value))
    text = str(value).strip()
    return text or None
