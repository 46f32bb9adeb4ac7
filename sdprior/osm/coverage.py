"""Does an extraction source cover the city? A cheap bounding-box test, before any projection.

A source (OSM or vector file) whose ways lie entirely outside the city's coverage box
(:meth:`sdprior.cities.City.coverage_bounds`: the extent plus the margin, or
:data:`~sdprior.settings.COVERAGE_RADIUS_M` around the origin for cities without an extent) is the
wrong file for that city: :func:`check_coverage` raises instead of letting the extraction write an
empty or misplaced store. Partial overlap is fine (the extraction clips).
"""

from __future__ import annotations

import numpy as np
import shapely

from ..cities import City
from ..errors import InputFileError

#: points per edge of the coverage box when it is mapped to longitude/latitude (its edges curve a little)
_EDGE_POINTS = 17


def lonlat_bounds(geometries: np.ndarray) -> tuple[float, float, float, float] | None:
    """(lon_min, lat_min, lon_max, lat_max) of WGS84 geometries, degrees; ``None`` when there is none."""
    if len(geometries) == 0:
        return None
    box = tuple(float(v) for v in shapely.total_bounds(geometries))
    return (box[0], box[1], box[2], box[3]) if np.isfinite(box).all() else None


def coverage_lonlat(city: City, frame: str, margin_m: float) -> tuple[float, float, float, float]:
    """The city's coverage box (city frame, see :meth:`City.coverage_bounds`) as a lon/lat box, degrees."""
    xmin, ymin, xmax, ymax = city.coverage_bounds(margin_m)
    t = np.linspace(0.0, 1.0, _EDGE_POINTS)
    x = np.concatenate(
        [xmin + (xmax - xmin) * t, np.full_like(t, xmax), xmax - (xmax - xmin) * t, np.full_like(t, xmin)]
    )
    y = np.concatenate(
        [np.full_like(t, ymin), ymin + (ymax - ymin) * t, np.full_like(t, ymax), ymax - (ymax - ymin) * t]
    )
    lon, lat = city.to_wgs84(x, y, frame)
    return float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())


def check_coverage(
    city: City,
    frame: str,
    margin_m: float,
    source_box: tuple[float, float, float, float] | None,
    source_name: str,
    n_ways: int,
) -> None:
    """Raise :class:`InputFileError` when ``source_box`` (lon/lat degrees of the source's ways) lies entirely
    outside the city's coverage box grown by ``margin_m`` metres; the message names the city, the source's
    box and the distance. ``None`` (a source without geometry) passes: the extraction reports it."""
    if source_box is None:
        return
    city_box = coverage_lonlat(city, frame, margin_m)
    if _overlap(source_box, city_box):
        return
    lon0, lat0, lon1, lat1 = source_box
    where = (
        f"{city.name}'s extent + {margin_m:g} m margin"
        if city.extent is not None
        else f"the area within {city.coverage_bounds()[2] / 1000:g} km of {city.name}'s origin ({city.name} has no known extent)"
    )
    raise InputFileError(
        f"{source_name} does not cover {city.name}: its {n_ways} ways lie in lat {lat0:.4f}..{lat1:.4f}, "
        f"lon {lon0:.4f}..{lon1:.4f}, {_distance_text(source_box, city_box)} from {where}; "
        f"pass --osm FILE with an extract of {city.name}"
    )


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _distance_text(source: tuple[float, float, float, float], city: tuple[float, float, float, float]) -> str:
    """Geodesic distance between the nearest points of two disjoint lon/lat boxes, as text."""
    import pyproj

    centre = ((city[0] + city[2]) / 2, (city[1] + city[3]) / 2)
    near_source = (min(max(centre[0], source[0]), source[2]), min(max(centre[1], source[1]), source[3]))
    near_city = (min(max(near_source[0], city[0]), city[2]), min(max(near_source[1], city[1]), city[3]))
    metres = float(pyproj.Geod(ellps="WGS84").inv(*near_source, *near_city)[2])
    if metres >= 10_000:
        return f"{metres / 1000:.0f} km"
    return f"{metres / 1000:.1f} km" if metres >= 1000 else f"{metres:.0f} m"
