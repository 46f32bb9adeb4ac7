"""Vector-map files: build a frame (:func:`vectors_frame`), write it (:func:`write_vectors`, GeoParquet,
atomic) and read one back checked (:func:`read_vectors`). The schema is :mod:`sdprior.vectors.schema`."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np
import numpy.typing as npt
import shapely

from ..classes import CLASSES
from ..errors import ConfigError, InputFileError, first_line
from .schema import (
    CITY,
    CLASS,
    GEOMETRY,
    GEOMETRY_CITY,
    SAMPLE_ID,
    SCORE,
    SD_CLASSES,
    VECTORS_ATTR,
    Role,
    check_role,
    check_vectors,
    metadata,
    sample_order,
)

if TYPE_CHECKING:
    import geopandas as gpd

#: one element of a sample: (class name or index in CLASSES, (K, 2) ego points in metres[, score])
Element: TypeAlias = tuple[str | int, npt.ArrayLike] | tuple[str | int, npt.ArrayLike, float]

#: the CRS of ``geometry_city`` when a file's samples lie in several cities
MULTI_CITY_CRS = "EPSG:4326"


def _class_name(value: str | int, where: str, names: Sequence[str] = CLASSES) -> str:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        if 0 <= int(value) < len(names):
            return names[int(value)]
    elif isinstance(value, str) and value in names:
        return value
    raise ConfigError(f"{where}: unknown class {value!r}; the classes are {', '.join(names)} (or their index)")


def ego_to_city(points: np.ndarray, pose: Sequence[float]) -> np.ndarray:
    """Ego points (K, 2) (x forward, y left, metres) -> city frame (x east, y north) of ``pose`` (x, y, yaw deg)."""
    x, y, yaw = (float(v) for v in pose)
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    return np.column_stack((x + c * points[:, 0] - s * points[:, 1], y + s * points[:, 0] + c * points[:, 1]))


def city_crs(city: str | None, frame: str | None = None, cities_file: str | Path | None = None) -> Any:
    """The pyproj CRS of ``city``'s frame (``frame``: its default one), ``None`` for an unknown city."""
    if city is None:
        return None
    from ..cities import get_city

    return get_city(city, cities_file).crs(frame)


def vectors_frame(
    samples: Mapping[str, Iterable[Element]],
    *,
    role: Role | None = None,
    poses: Mapping[str, Sequence[float]] | None = None,
    cities: str | Mapping[str, str | None] | None = None,
    city_frame: str | None = None,
    range_m: Sequence[float] | None = None,
    cities_file: str | Path | None = None,
) -> gpd.GeoDataFrame:
    """A checked vector frame from per-sample elements, in the order given (samples, then elements).

    ``samples`` maps each sample id to its elements ``(class, points)`` (ground truth) or ``(class, points,
    score)`` (predictions); ``class`` is a name of :data:`~sdprior.classes.CLASSES` or its index (role
    ``"sd"``: of :data:`~sdprior.vectors.schema.SD_CLASSES`, the SD categories), ``points``
    a (K >= 2, 2) array in the sample's ego frame (metres, x forward, y left). A sample with no element is
    kept in the file's metadata. ``role`` defaults to ``"pred"`` when the elements have scores.

    With ``poses`` (sample id -> city-frame pose x, y metres, yaw degrees CCW from east) the frame gets
    ``geometry_city``: in the CRS of ``cities`` (one city name for all, or sample id -> city) in frame
    ``city_frame`` (default: the city's default frame); several cities give WGS84 (EPSG:4326) and a
    ``city`` column; no city gives a ``geometry_city`` without CRS. Samples without a pose are refused.
    """
    import geopandas as gpd
    import pandas as pd

    ids, classes, scores, arrays = [], [], [], []
    class_names = SD_CLASSES if role == "sd" else CLASSES
    has_score: set[bool] = set()
    for sample, elements in samples.items():
        for k, element in enumerate(elements):
            where = f"sample {sample!r} element {k}"
            if not isinstance(element, (tuple, list)) or len(element) not in (2, 3):
                raise ConfigError(f"{where}: an element is (class, points) or (class, points, score)")
            points = np.asarray(element[1], dtype=np.float64)
            if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
                raise ConfigError(f"{where}: points must be a (K >= 2, 2) array; got shape {points.shape}")
            if not np.isfinite(points).all():
                raise ConfigError(f"{where}: points must be finite (no NaN or infinity)")
            has_score.add(len(element) == 3)
            ids.append(str(sample))
            classes.append(_class_name(element[0], where, class_names))
            scores.append(float(element[2]) if len(element) == 3 else np.nan)
            arrays.append(points)
    if len(has_score) > 1:
        raise ConfigError("either every element has a score (predictions) or none has (ground truth)")
    scored = has_score == {True}
    role = check_role(role or ("pred" if scored else "gt"))
    if role == "pred" and arrays and not scored:
        raise ConfigError("prediction elements need a score: give (class, points, score)")
    sample_ids = [str(s) for s in samples]
    data: dict[str, Any] = {SAMPLE_ID: pd.Series(ids, dtype=object), CLASS: pd.Series(classes, dtype=object)}
    if role == "pred":
        data[SCORE] = np.asarray(scores, dtype=np.float64)
    frame = gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(_linestrings(arrays), crs=None))
    extra: dict[str, Any] = {}
    if poses is not None:
        city_of = _cities_of(sample_ids, cities, cities_file)
        missing = [s for s in sample_ids if s not in poses]
        if missing:
            raise ConfigError(f"poses: {len(missing)} sample(s) have no pose (first {missing[0]!r})")
        city_arrays = [ego_to_city(a, poses[s]) for a, s in zip(arrays, ids)]
        known = sorted({c for c in city_of.values() if c is not None})
        if len(known) > 1 or (known and any(c is None for c in city_of.values())):
            crs: Any = MULTI_CITY_CRS
            city_geoms = _to_wgs84(city_arrays, [city_of[s] for s in ids], city_frame, cities_file)
        else:
            crs = city_crs(known[0] if known else None, city_frame, cities_file)
            city_geoms = _linestrings(city_arrays)
        frame[GEOMETRY_CITY] = gpd.GeoSeries(city_geoms, crs=crs)
        if any(c is not None for c in city_of.values()):
            frame[CITY] = pd.Series([city_of[s] for s in ids], dtype=object)
        extra = {"city_crs": None if crs is None else _crs_text(crs)}
        if city_frame:
            extra["city_frame"] = city_frame
    frame.attrs[VECTORS_ATTR] = metadata(role, sample_ids, range_m, **extra)
    check_vectors(frame, role)
    return frame


def _crs_text(crs: Any) -> str:
    import pyproj

    return str(pyproj.CRS.from_user_input(crs).to_string())


def _cities_of(
    sample_ids: list[str], cities: str | Mapping[str, str | None] | None, cities_file: str | Path | None
) -> dict[str, str | None]:
    """Each sample's city, by its registry name (an alias such as ``boston`` becomes ``boston-seaport``)."""
    from ..cities import get_city

    if cities is None or isinstance(cities, str):
        given: dict[str, str | None] = {s: cities for s in sample_ids}
    else:
        given = {s: (None if cities.get(s) is None else str(cities.get(s))) for s in sample_ids}
    names = {c: get_city(c, cities_file).name for c in set(given.values()) if c is not None}
    return {s: (None if c is None else names[c]) for s, c in given.items()}


def _to_wgs84(
    arrays: list[np.ndarray],
    cities: list[str | None],
    frame: str | None,
    cities_file: str | Path | None,
) -> np.ndarray:
    """City-frame lines of several cities as WGS84 lon/lat lines (one transform per city)."""
    from ..cities import get_city

    out = list(_linestrings(arrays))
    for name in sorted({c for c in cities if c is not None}):
        rows = [i for i, c in enumerate(cities) if c == name]
        city = get_city(name, cities_file)
        coords = np.concatenate([arrays[i] for i in rows])
        lon, lat = city.to_wgs84(coords[:, 0], coords[:, 1], frame)
        lonlat = np.column_stack((lon, lat))
        bounds = np.cumsum([0] + [len(arrays[i]) for i in rows])
        for j, i in enumerate(rows):
            out[i] = shapely.linestrings(lonlat[bounds[j] : bounds[j + 1]])
    unknown = [i for i, c in enumerate(cities) if c is None]
    if unknown:
        raise ConfigError(
            f"cities: {len(unknown)} element(s) of samples without a city among samples of several cities; "
            "give every sample's city"
        )
    return np.asarray(out, dtype=object)


def _linestrings(arrays: list[np.ndarray]) -> np.ndarray:
    """(K, 2) arrays -> an object array of shapely LineStrings (one vectorised call)."""
    if not arrays:
        return np.empty(0, dtype=object)
    coords = np.concatenate(arrays)
    index = np.repeat(np.arange(len(arrays)), [len(a) for a in arrays])
    return np.asarray(shapely.linestrings(coords, indices=index), dtype=object)


def frame_role(frame: gpd.GeoDataFrame) -> Role:
    """The role a frame's metadata gives, else ``"pred"`` when it has a score column, else ``"gt"``."""
    meta = frame.attrs.get(VECTORS_ATTR) or {}
    if meta.get("role") in ("pred", "gt", "sd"):
        return check_role(meta["role"])
    return "pred" if SCORE in frame.columns else "gt"


def write_vectors(path: str | os.PathLike[str], frame: gpd.GeoDataFrame) -> Path:
    """Write a vector frame as GeoParquet (checked first; atomic: the file appears whole or not at all).

    The file-level metadata (samples, role, range) is completed from the frame where it is missing.
    ``geopandas.read_parquet(path)`` reads it back with each geometry column's CRS. Returns ``path``.
    """
    from ..atomicio import atomic_path

    path = Path(path)
    role = frame_role(frame)
    check_vectors(frame, role, path)
    frame = frame.copy()
    meta = dict(frame.attrs.get(VECTORS_ATTR) or {})
    meta.setdefault("schema_version", 1)
    meta["role"] = role
    meta["sample_ids"] = sample_order(frame)
    frame.attrs[VECTORS_ATTR] = meta
    with atomic_path(path, suffix=".parquet") as tmp:
        frame.to_parquet(tmp, index=False)
    return path


def read_vectors(path: str | os.PathLike[str], role: str) -> gpd.GeoDataFrame:
    """Read and check a vector GeoParquet file (``role``: ``"pred"``, ``"gt"`` or ``"sd"``, see :func:`check_vectors`).

    A missing file, a file that is not Parquet, a Parquet file without GeoParquet metadata, missing
    columns, unknown classes, non-LineString geometries, NaN coordinates and (predictions) a missing or
    NaN score are each one line of :class:`~sdprior.errors.InputFileError`. The frame's ``attrs`` keep the
    file-level metadata.
    """
    import geopandas as gpd
    import pyarrow as pa

    role = check_role(role)
    path = Path(path)
    if not path.exists():
        raise InputFileError(f"vector file not found: {path}")
    if path.is_dir():
        raise InputFileError(f"{path} is a directory, not a GeoParquet vector file")
    try:
        with warnings.catch_warnings():  # NaN coordinates: refused below in one line, not warned about here
            warnings.filterwarnings("ignore", "invalid value encountered", RuntimeWarning)
            frame = gpd.read_parquet(path)
    except pa.ArrowInvalid as exc:
        raise InputFileError(
            f"{path}: not a Parquet file ({first_line(exc)}); expected a GeoParquet vector file"
        ) from None
    except ValueError as exc:
        if "geo" in str(exc).lower():
            raise InputFileError(
                f"{path}: a Parquet file without GeoParquet metadata (no 'geo' key); write it with "
                "GeoPandas' to_parquet or sdprior.vectors.write_vectors"
            ) from None
        raise InputFileError(f"{path}: cannot read as GeoParquet: {first_line(exc)}") from None
    except (OSError, pa.ArrowException) as exc:
        raise InputFileError(f"{path}: cannot read as GeoParquet: {first_line(exc)}") from None
    try:
        active: str | None = frame.geometry.name
    except AttributeError:  # no active geometry column
        active = None
    if GEOMETRY not in frame.columns and active is not None:
        frame = frame.rename_geometry(GEOMETRY)
    check_vectors(frame, role, path)
    return frame
