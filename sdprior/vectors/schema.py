"""The vector-map file schema: one row per map element (a polyline with a class, and a score for predictions).

Columns (GeoParquet, written by :func:`sdprior.vectors.write_vectors`):

``sample_id``  str: the sample (nuScenes sample token, ``<log>_<timestamp_ns>`` for Argoverse 2, ...)
``class``      str: one of :data:`VECTOR_CLASSES` (SD-prior files, role ``"sd"``: one of :data:`SD_CLASSES`, the
               SD category of the piece; :mod:`sdprior.vectors.sd` adds the OSM attribute columns)
``score``      float: the element's confidence (predictions only; ground truth has none)
``geometry``   LineString, ego frame of the sample: metres, x forward, y left, ego at the origin; no CRS
               (the ego frame moves with the vehicle, so no CRS can describe it)
``geometry_city`` (optional) the same line in the city frame of the sample's pose, with that frame's CRS
               (:meth:`sdprior.cities.City.crs`: a PROJ definition, e.g. the topocentric east-north frame
               of a nuScenes map, or the UTM-offset frame of an Argoverse 2 city). A file whose samples lie
               in several cities cannot share one CRS: its ``geometry_city`` is WGS84 longitude/latitude
               (EPSG:4326) instead, and the ``city`` column names each row's city; a city frame that is not
               known (poses given without a city) gives a ``geometry_city`` without CRS (city metres, x east,
               y north, origin the map's).
``city``       (optional) str: the city / map name of the sample's pose

File-level metadata (the frame's ``attrs[VECTORS_ATTR]``, kept by GeoParquet through pandas' attrs):
``sample_ids`` lists every sample of the file, in order, including those without any element (a ground-truth
sample with no map element in its patch still counts as a frame); ``range_m`` the patch the file was made
for; ``role`` ``"pred"``, ``"gt"`` or ``"sd"``. A file written by another tool without it has as samples the distinct
``sample_id`` values, in order of first appearance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import shapely

from ..classes import CLASSES
from ..errors import InputFileError

#: the element classes, in :data:`sdprior.classes.CLASSES` order
VECTOR_CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
assert VECTOR_CLASSES == CLASSES, "the vector classes must be the raster channels, in order"

SAMPLE_ID = "sample_id"
CLASS = "class"
SCORE = "score"
GEOMETRY = "geometry"
GEOMETRY_CITY = "geometry_city"
CITY = "city"

#: the columns every file has (predictions add :data:`SCORE`)
REQUIRED_COLUMNS: tuple[str, ...] = (SAMPLE_ID, CLASS, GEOMETRY)
#: the columns a file may add
OPTIONAL_COLUMNS: tuple[str, ...] = (SCORE, GEOMETRY_CITY, CITY)

#: key of the file-level metadata in ``GeoDataFrame.attrs``
VECTORS_ATTR = "sdprior_vectors"
SCHEMA_VERSION = 1

#: the classes of SD-prior rows (role ``"sd"``): the SD categories, in raster channel order
SD_CLASSES: tuple[str, ...] = ("road", "link", "special", "service")

Role = Literal["pred", "gt", "sd"]
ROLES: tuple[str, ...] = ("pred", "gt", "sd")

_LINESTRING = 1


def _where(path: str | Path | None) -> str:
    return f"{path}: " if path is not None else ""


def _rows(mask: np.ndarray) -> str:
    """' (rows 3, 7, ...)' of the True entries of ``mask``."""
    rows = np.flatnonzero(mask)
    shown = ", ".join(str(int(r)) for r in rows[:5]) + (", ..." if len(rows) > 5 else "")
    return f"{len(rows)} row(s) ({shown})"


def check_role(role: str) -> Role:
    """``role`` when it is ``"pred"``, ``"gt"`` or ``"sd"``, else :class:`~sdprior.errors.InputFileError`."""
    if role not in ROLES:
        raise InputFileError(f"role must be 'pred', 'gt' or 'sd'; got {role!r}")
    return role  # type: ignore[return-value]


def check_vectors(frame: Any, role: str, path: str | Path | None = None) -> None:
    """Check that ``frame`` (a GeoDataFrame) follows the schema for ``role`` (``"pred"`` or ``"gt"``).

    Refused, each with one line naming ``path`` and the offending rows: a missing column, a ``sample_id`` or
    ``class`` that is not a string, an unknown class, a geometry that is not a LineString of at least two
    points (None, empty, Point, MultiLineString, Polygon...), NaN or infinite coordinates, and for
    predictions a missing, non-numeric or non-finite ``score``. Errors are
    :class:`~sdprior.errors.InputFileError`.
    """
    import geopandas as gpd
    import pandas as pd

    role = check_role(role)
    where = _where(path)
    what = {"pred": "prediction", "gt": "ground-truth", "sd": "SD-prior"}[role]
    if not isinstance(frame, gpd.GeoDataFrame):
        raise InputFileError(f"{where}expected a GeoDataFrame of {what} vectors; got {type(frame).__name__}")
    needed = (*REQUIRED_COLUMNS, SCORE) if role == "pred" else REQUIRED_COLUMNS
    missing = [c for c in needed if c not in frame.columns]
    if missing:
        hint = " (predictions need a score per element)" if missing == [SCORE] else ""
        raise InputFileError(
            f"{where}missing column(s) {', '.join(missing)} of {what} vectors{hint}; "
            f"the columns are {', '.join(needed)} (see sdprior.vectors.schema)"
        )
    for column in (SAMPLE_ID, CLASS):
        values = frame[column].to_numpy(dtype=object)
        bad = np.array([not isinstance(v, str) for v in values], dtype=bool)
        if bad.any():
            raise InputFileError(f"{where}column {column!r} must hold strings: {_rows(bad)} do not")
    classes = frame[CLASS].to_numpy(dtype=object)
    known = SD_CLASSES if role == "sd" else VECTOR_CLASSES
    unknown = ~np.isin(classes, np.asarray(known, dtype=object))
    if unknown.any():
        names = ", ".join(repr(c) for c in sorted({str(c) for c in classes[unknown]})[:5])
        raise InputFileError(f"{where}unknown class {names} in {_rows(unknown)}; the classes are {', '.join(known)}")
    for column in (GEOMETRY, GEOMETRY_CITY):
        if column not in frame.columns:
            continue
        _check_lines(frame[column], column, where)
    if role == "pred":
        scores = frame[SCORE]
        if not pd.api.types.is_numeric_dtype(scores.dtype) or pd.api.types.is_bool_dtype(scores.dtype):
            raise InputFileError(f"{where}column 'score' must hold numbers; it holds {scores.dtype}")
        values = scores.to_numpy(dtype=np.float64, na_value=np.nan)
        bad = ~np.isfinite(values)
        if bad.any():
            raise InputFileError(f"{where}score must be a finite number: {_rows(bad)} are NaN, missing or infinite")
    if CITY in frame.columns:
        cities = frame[CITY].to_numpy(dtype=object)
        bad = np.array(
            [not (c is None or isinstance(c, str) or (isinstance(c, float) and math.isnan(c))) for c in cities]
        )
        if bad.any():
            raise InputFileError(f"{where}column 'city' must hold strings: {_rows(bad)} do not")


def _check_lines(column: Any, name: str, where: str) -> None:
    import geopandas as gpd

    if not isinstance(column, gpd.GeoSeries):
        raise InputFileError(f"{where}column {name!r} is not a geometry column")
    geoms = np.asarray(column.array, dtype=object)
    type_ids = shapely.get_type_id(geoms)  # -1 for None
    not_line = (type_ids != _LINESTRING) | shapely.is_empty(geoms)
    if not_line.any():
        kinds = sorted(
            {"None" if g is None else g.geom_type + (" (empty)" if g.is_empty else "") for g in geoms[not_line]}
        )
        raise InputFileError(
            f"{where}{name!r} must be LineStrings of at least 2 points: {_rows(not_line)} are {', '.join(kinds[:4])}"
        )
    coords, index = shapely.get_coordinates(geoms, return_index=True)
    bad_points = ~np.isfinite(coords).all(axis=1)
    if bad_points.any():
        bad = np.zeros(len(geoms), dtype=bool)
        bad[index[bad_points]] = True
        raise InputFileError(f"{where}{name!r} has NaN or infinite coordinates in {_rows(bad)}")


def sample_order(frame: Any) -> list[str]:
    """The samples of a vector frame, in order: the ``sample_ids`` of its metadata (which also lists the
    samples without any element), then any other ``sample_id`` of its rows in order of first appearance."""
    meta = frame.attrs.get(VECTORS_ATTR) or {}
    listed = [str(s) for s in meta.get("sample_ids") or ()]
    seen = set(listed)
    extra = [s for s in dict.fromkeys(frame[SAMPLE_ID].tolist()) if s not in seen]
    return listed + extra


def metadata(
    role: Role, sample_ids: Sequence[str], range_m: Sequence[float] | None = None, **extra: Any
) -> dict[str, Any]:
    """The file-level metadata dict stored in ``attrs[VECTORS_ATTR]`` (JSON-ready)."""
    out: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "role": role, "sample_ids": [str(s) for s in sample_ids]}
    if range_m is not None:
        out["range_m"] = [float(v) for v in range_m]
    out.update(extra)
    return out
