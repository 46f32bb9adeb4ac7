"""City registry: the nuScenes maps, the Argoverse 2 cities and user-defined cities.

A :class:`City` knows its origin (degrees), its extent in the city frame (metres, x east / y north,
from the origin; ``None`` when unknown: such cities are never clipped) and the map frames it can use.
User-defined cities come from a TOML or JSON file (``--cities FILE``)::

    [[city]]
    name = "zurich-oerlikon"
    dataset = "custom"          # optional
    aliases = ["ZRH"]           # optional
    origin = [47.4030, 8.5300]  # lat, lon in degrees of the SOUTH-WEST corner (as nuScenes map origins)
    extent = [2000, 1500]       # optional, metres east x north from that corner (no extent: no clipping)
    frame = "topocentric"       # optional: topocentric | devkit-spherical | mercator-scaled | utm-offset
    utm_zone = 32               # required with frame = "utm-offset"
"""

from __future__ import annotations

import difflib
import json
import math
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from .errors import CityError, FrameError, first_line
from .frames import FRAMES, frame_crs, frame_proj_string, transformer_to_city
from .settings import COVERAGE_RADIUS_M

if TYPE_CHECKING:
    import pyproj


@dataclass(frozen=True)
class City:
    """A city with its map frame. Origin in degrees; extent in metres (x east, y north) or ``None``."""

    name: str
    dataset: str
    origin_lat: float
    origin_lon: float
    extent: tuple[float, float] | None = None
    aliases: tuple[str, ...] = ()
    default_frame: str = "topocentric"
    frames: tuple[str, ...] = ("topocentric",)
    utm_zone: int | None = None

    def proj_string(self, frame: str | None = None) -> str:
        """PROJ definition of the city frame ``frame`` (default: the city's default frame)."""
        frame = frame or self.default_frame
        if frame not in self.frames:
            raise FrameError(
                f"frame {frame!r} is not available for city {self.name!r}; use one of: {', '.join(self.frames)}"
            )
        return frame_proj_string(frame, self.origin_lat, self.origin_lon, self.utm_zone)

    def crs(self, frame: str | None = None) -> pyproj.CRS:
        """pyproj CRS of the city frame."""
        return frame_crs(self.proj_string(frame))

    def to_city(
        self, lon: npt.ArrayLike, lat: npt.ArrayLike, frame: str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 longitude/latitude (degrees) -> city-frame x east, y north (metres)."""
        lon_a = np.asarray(lon, dtype=float)
        lat_a = np.asarray(lat, dtype=float)
        if (
            np.any(~np.isfinite(lon_a))
            or np.any(~np.isfinite(lat_a))
            or np.any(np.abs(lat_a) > 90)
            or np.any(np.abs(lon_a) > 180)
        ):
            raise FrameError(
                f"coordinates out of range for city {self.name!r}: longitude must be in [-180, 180], latitude in [-90, 90]"
            )
        x, y = transformer_to_city(self.proj_string(frame)).transform(lon_a, lat_a)
        return np.asarray(x), np.asarray(y)

    def to_wgs84(self, x: npt.ArrayLike, y: npt.ArrayLike, frame: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """City-frame x, y (metres) -> WGS84 longitude, latitude (degrees)."""
        lon, lat = transformer_to_city(self.proj_string(frame)).transform(
            np.asarray(x, dtype=float), np.asarray(y, dtype=float), direction="INVERSE"
        )
        return np.asarray(lon), np.asarray(lat)

    def bounds(self, margin_m: float = 0.0) -> tuple[float, float, float, float] | None:
        """(xmin, ymin, xmax, ymax) of the extent grown by ``margin_m``, city frame; ``None`` if unknown."""
        if self.extent is None:
            return None
        return (-margin_m, -margin_m, self.extent[0] + margin_m, self.extent[1] + margin_m)

    def coverage_bounds(self, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax), city frame: the box an extraction source must overlap.

        The extent grown by ``margin_m`` (as :meth:`bounds`), or, for a city without a known extent, the
        square of half-side :data:`~sdprior.settings.COVERAGE_RADIUS_M` around the origin.
        """
        box = self.bounds(margin_m)
        if box is not None:
            return box
        r = COVERAGE_RADIUS_M
        return (-r, -r, r, r)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly description (used by ``sdprior cities --json`` and store metadata)."""
        return {
            "name": self.name,
            "dataset": self.dataset,
            "aliases": list(self.aliases),
            "origin": [self.origin_lat, self.origin_lon],
            "extent": list(self.extent) if self.extent else None,
            "default_frame": self.default_frame,
            "frames": list(self.frames),
            "utm_zone": self.utm_zone,
            "crs": self.proj_string(),
        }


_NUSCENES_FRAMES = ("topocentric", "devkit-spherical", "mercator-scaled")


def _nuscenes(name: str, lat: float, lon: float, extent: tuple[float, float], aliases: tuple[str, ...]) -> City:
    return City(name, "nuscenes", lat, lon, extent, aliases, "topocentric", _NUSCENES_FRAMES)


def _av2(code: str, long_name: str, zone: int, lat: float, lon: float) -> City:
    return City(code, "av2", lat, lon, None, (code.lower(), long_name), "utm-offset", ("utm-offset",), zone)


BUILTIN_CITIES: tuple[City, ...] = (
    _nuscenes("boston-seaport", 42.336849169438615, -71.05785369873047, (2979.5, 2118.1), ("boston",)),
    _nuscenes("singapore-onenorth", 1.2882100868743724, 103.78475189208984, (1585.6, 2025.0), ("onenorth",)),
    _nuscenes(
        "singapore-hollandvillage", 1.2993652317780957, 103.78217697143555, (2808.3, 2922.9), ("hollandvillage",)
    ),
    _nuscenes("singapore-queenstown", 1.2782562240223188, 103.76741409301758, (3228.6, 3687.1), ("queenstown",)),
    _av2("ATX", "austin", 14, 30.27464237939507, -97.7404457407424),
    _av2("DTW", "detroit", 17, 42.29993066912924, -83.17555750783717),
    _av2("MIA", "miami", 17, 25.77452579915163, -80.19656914449405),
    _av2("PAO", "palo-alto", 10, 37.416065, -122.13571963362166),
    _av2("PIT", "pittsburgh", 17, 40.44177902989321, -80.01294377242584),
    _av2("WDC", "washington-dc", 18, 38.889377, -77.0355047439081),
)


@dataclass
class CityRegistry:
    """Built-in cities plus those of an optional user file; lookup by name or alias, case-insensitive."""

    cities: list[City] = field(default_factory=lambda: list(BUILTIN_CITIES))

    def _names(self) -> dict[str, City]:
        table: dict[str, City] = {}
        for city in self.cities:
            for key in (city.name, *city.aliases):
                table[key.lower()] = city
        return table

    def get(self, name: str) -> City:
        """The city called ``name`` (or one of its aliases); :class:`CityError` with suggestions otherwise."""
        table = self._names()
        city = table.get(name.strip().lower())
        if city is not None:
            return city
        close = difflib.get_close_matches(name.strip().lower(), list(table), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(sorted({table[c].name for c in close}))}?" if close else ""
        raise CityError(f"unknown city {name!r}{hint} (run 'sdprior cities' to list them)")

    def add(self, cities: Iterable[City]) -> None:
        """Add user cities; a user city may not reuse a name or alias already taken."""
        for city in cities:
            taken = self._names()
            for key in (city.name, *city.aliases):
                if key.lower() in taken:
                    raise CityError(
                        f"city {city.name!r}: name or alias {key!r} is already used by {taken[key.lower()].name!r}"
                    )
            self.cities.append(city)


def load_registry(cities_file: str | Path | None = None) -> CityRegistry:
    """Registry of the built-in cities, plus those defined in ``cities_file`` (TOML or JSON)."""
    registry = CityRegistry()
    if cities_file is not None:
        registry.add(read_cities_file(cities_file))
    return registry


def get_city(name: str | City, cities_file: str | Path | None = None) -> City:
    """Look a city up by name or alias, in the built-ins and the optional user file (a :class:`City` as is)."""
    if isinstance(name, City):
        return name
    return load_registry(cities_file).get(name)


def read_cities_file(path: str | Path) -> list[City]:
    """Parse and validate a TOML or JSON city file (see the module docstring for its fields)."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib

    path = Path(path)
    if not path.is_file():
        raise CityError(f"cities file not found: {path}")
    text = path.read_bytes()
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text.decode("utf-8"))
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise CityError(f"cities file {path.name}: unknown extension (use .toml or .json)")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CityError(f"cities file {path.name} is not valid {path.suffix[1:].upper()}: {first_line(exc)}") from None
    entries = data.get("city", data.get("cities")) if isinstance(data, dict) else data
    if not isinstance(entries, list) or not entries:
        raise CityError(
            f"cities file {path.name}: expected a list of cities ('[[city]]' tables in TOML, a list or {{\"cities\": [...]}} in JSON)"
        )
    return [_parse_city(entry, f"{path.name}: city #{i + 1}") for i, entry in enumerate(entries)]


_CITY_KEYS = {"name", "dataset", "aliases", "origin", "extent", "frame", "utm_zone"}


def _parse_city(entry: object, where: str) -> City:
    if not isinstance(entry, dict):
        raise CityError(f"{where}: expected a table of fields")
    unknown = set(entry) - _CITY_KEYS
    if unknown:
        raise CityError(
            f"{where}: unknown field(s) {', '.join(sorted(unknown))}; allowed: {', '.join(sorted(_CITY_KEYS))}"
        )
    name = entry.get("name")
    if not isinstance(name, str) or not name.strip():
        raise CityError(f"{where}: 'name' must be a non-empty string")
    where = f"{where} ({name})"
    origin = entry.get("origin")
    if not (isinstance(origin, list) and len(origin) == 2 and all(_is_number(v) for v in origin)):
        raise CityError(f"{where}: 'origin' must be [latitude, longitude] in degrees")
    lat, lon = float(origin[0]), float(origin[1])
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise CityError(
            f"{where}: origin {lat}, {lon} is out of range (latitude in [-90, 90], longitude in [-180, 180])"
        )
    extent = entry.get("extent")
    if extent is not None:
        if not (isinstance(extent, list) and len(extent) == 2 and all(_is_number(v) and v > 0 for v in extent)):
            raise CityError(f"{where}: 'extent' must be [width_east_m, height_north_m] with positive metres")
        extent = (float(extent[0]), float(extent[1]))
    aliases = entry.get("aliases", [])
    if not (isinstance(aliases, list) and all(isinstance(a, str) and a for a in aliases)):
        raise CityError(f"{where}: 'aliases' must be a list of strings")
    frame = entry.get("frame", "topocentric")
    if frame not in FRAMES:
        raise CityError(f"{where}: unknown frame {frame!r}; use one of: {', '.join(FRAMES)}")
    zone = entry.get("utm_zone")
    if frame == "utm-offset":
        if not (isinstance(zone, int) and 1 <= zone <= 60):
            raise CityError(f"{where}: frame 'utm-offset' needs 'utm_zone' (an integer 1-60)")
        frames: tuple[str, ...] = ("utm-offset",)
    else:
        frames = tuple(f for f in FRAMES if f != "utm-offset")
    dataset = entry.get("dataset", "custom")
    if not isinstance(dataset, str):
        raise CityError(f"{where}: 'dataset' must be a string")
    return City(name.strip(), dataset, lat, lon, extent, tuple(aliases), frame, frames, zone)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
