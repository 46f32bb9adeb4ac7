"""Map frames: each city frame is a real CRS definition, so every conversion goes through pyproj.

A city frame has metres, x east, y north and its origin at the city's reference point. The frames are:

``topocentric``
    WGS84 topocentric east-north at the origin (the frame P-MapNet uses for nuScenes). PROJ's
    ellipsoidal orthographic projection centred on the origin gives exactly the east/north components
    of the local east-north-up vector of a point on the ellipsoid (checked against an ECEF -> ENU
    computation to < 1e-8 m in the tests).
``devkit-spherical``
    The nuScenes devkit's pose-export formula: bearing + distance on a sphere of radius 6378137 m,
    i.e. a spherical azimuthal equidistant projection centred on the origin (WGS84 latitudes used as
    spherical ones, as the devkit does).
``mercator-scaled``
    EPSG:3857 (Web Mercator) shifted to the origin and scaled by cos(latitude of origin), the correction
    that makes Web Mercator metres true to scale near the origin.
``utm-offset``
    Argoverse 2: UTM (WGS84) of a given zone minus the UTM coordinates of the city origin, expressed as
    a transverse Mercator with false easting/northing.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

from .errors import FrameError

if TYPE_CHECKING:
    import pyproj

FRAMES = ("topocentric", "devkit-spherical", "mercator-scaled", "utm-offset")

#: Sphere radius of the nuScenes devkit formula and of Web Mercator (metres).
SPHERE_RADIUS_M = 6378137.0


def frame_proj_string(frame: str, lat0: float, lon0: float, utm_zone: int | None = None) -> str:
    """PROJ string of ``frame`` with origin (``lat0``, ``lon0``) in degrees."""
    if frame == "topocentric":
        return f"+proj=ortho +lat_0={lat0!r} +lon_0={lon0!r} +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    if frame == "devkit-spherical":
        return f"+proj=aeqd +lat_0={lat0!r} +lon_0={lon0!r} +x_0=0 +y_0=0 +R={SPHERE_RADIUS_M!r} +units=m +no_defs"
    if frame == "mercator-scaled":
        k = math.cos(math.radians(lat0))
        northing = SPHERE_RADIUS_M * math.log(math.tan(math.pi / 4 + math.radians(lat0) / 2))
        return (
            f"+proj=merc +a={SPHERE_RADIUS_M!r} +b={SPHERE_RADIUS_M!r} +lon_0={lon0!r} "
            f"+k={k!r} +x_0=0 +y_0={-k * northing!r} +units=m +nadgrids=@null +no_defs"
        )
    if frame == "utm-offset":
        if utm_zone is None or not 1 <= int(utm_zone) <= 60:
            raise FrameError(f"frame 'utm-offset' needs a UTM zone between 1 and 60 (got {utm_zone!r})")
        zone = int(utm_zone)
        east0, north0 = _utm_of(lat0, lon0, zone)
        lon_c = zone * 6 - 183
        return (
            f"+proj=tmerc +lat_0=0 +lon_0={lon_c} +k=0.9996 +x_0={500000.0 - east0!r} "
            f"+y_0={-north0!r} +datum=WGS84 +units=m +no_defs"
        )
    raise FrameError(f"unknown frame {frame!r}; known frames: {', '.join(FRAMES)}")


def _utm_of(lat: float, lon: float, zone: int) -> tuple[float, float]:
    """UTM (northern hemisphere, WGS84) easting/northing of a point, metres."""
    import pyproj

    utm = pyproj.CRS.from_proj4(f"+proj=utm +zone={zone} +datum=WGS84 +units=m +no_defs")
    east, north = pyproj.Transformer.from_crs("EPSG:4326", utm, always_xy=True).transform(lon, lat)
    return float(east), float(north)


@lru_cache(maxsize=64)
def frame_crs(proj_string: str) -> pyproj.CRS:
    """The pyproj CRS of a PROJ string (cached)."""
    import pyproj

    return pyproj.CRS.from_proj4(proj_string)


@lru_cache(maxsize=64)
def transformer_to_city(proj_string: str) -> pyproj.Transformer:
    """Transformer WGS84 (lon, lat degrees) -> city frame (x east, y north metres)."""
    import pyproj

    return pyproj.Transformer.from_crs("EPSG:4326", frame_crs(proj_string), always_xy=True)
