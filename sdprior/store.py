"""SD-map store: one GeoParquet file per extraction, in a city frame, with sdprior metadata.

Columns: ``osm_id`` (int64, null when the source has none), ``highway``, ``category``
(road/link/special/service), ``name``, ``oneway``, ``lanes``, ``layer``, ``bridge``, ``tunnel``,
``length_m`` and ``geometry`` (LineString, city-frame metres, the city's CRS set). The file's key-value
metadata ``sdprior`` holds a JSON object: city, dataset, frame and its PROJ definition, source file
name and sha256, preset and categories, margin, clip box, tool version and creation time.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pyarrow.parquet as pq
import shapely

from .atomicio import atomic_path
from .errors import InputFileError

METADATA_KEY = b"sdprior"

COLUMNS = ("osm_id", "highway", "category", "name", "oneway", "lanes", "layer", "bridge", "tunnel", "length_m")


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_store(gdf: gpd.GeoDataFrame, path: str | Path, metadata: dict[str, Any]) -> None:
    """Write ``gdf`` as GeoParquet with ``metadata`` under the ``sdprior`` key, atomically.

    geopandas writes the GeoParquet ``geo`` metadata; pyarrow then adds ours to the same schema
    (geopandas' public writer has no hook for extra file metadata, hence the second, cheap pass).
    """
    path = Path(path)
    with atomic_path(path, suffix=".parquet") as tmp:
        gdf.to_parquet(tmp, index=False)
        table = pq.read_table(tmp)
        merged = dict(table.schema.metadata or {})
        merged[METADATA_KEY] = json.dumps(metadata, sort_keys=True).encode("utf-8")
        pq.write_table(table.replace_schema_metadata(merged), tmp)


def read_store_metadata(path: str | Path) -> dict[str, Any]:
    """The ``sdprior`` metadata object of a store (empty dict for foreign GeoParquet files)."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError) as exc:
        raise InputFileError(f"{path}: not a readable GeoParquet store ({str(exc).splitlines()[0]})") from None
    raw = meta.get(METADATA_KEY)
    return json.loads(raw) if raw else {}


@dataclass
class SDMap:
    """An SD map in a city frame, ready for rasterisation.

    ``gdf`` holds one row per way (city-frame metres). ``lines`` lists each LineString part as a (K, 2)
    float64 array of x east, y north metres; ``line_category`` and ``line_highway`` give, per entry of
    ``lines``, its category and highway value; ``line_row`` the row of ``gdf`` it comes from.
    """

    gdf: gpd.GeoDataFrame
    metadata: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    sha256: str | None = None  # of the store file, taken when it was opened (None for in-memory maps)

    @classmethod
    def from_lines(
        cls,
        lines: Sequence[np.ndarray],
        categories: Sequence[str] | None = None,
        city: str = "custom",
        crs: Any = None,
        clip_bounds: tuple[float, float, float, float] | None = None,
    ) -> SDMap:
        """Build an in-memory SD map from city-frame coordinate arrays (for tests and hand-made maps)."""
        geoms = [shapely.linestrings(np.asarray(line, dtype=float)) for line in lines]
        cats = list(categories) if categories is not None else ["road"] * len(geoms)
        gdf = gpd.GeoDataFrame(
            {"highway": [None] * len(geoms), "category": cats, "length_m": shapely.length(geoms)},
            geometry=geoms,
            crs=crs,
        )
        return cls(gdf, {"city": city, "clip_bounds": list(clip_bounds) if clip_bounds else None})

    @property
    def city(self) -> str | None:
        """City name recorded at extraction (``None`` if unknown)."""
        return self.metadata.get("city")

    @property
    def clip_bounds(self) -> tuple[float, float, float, float] | None:
        """(xmin, ymin, xmax, ymax) city-frame box the store was clipped to; ``None`` if not clipped."""
        box = self.metadata.get("clip_bounds")
        return tuple(box) if box else None

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the geometries, city-frame metres."""
        return tuple(float(v) for v in self.gdf.total_bounds)

    @cached_property
    def _parts(self) -> tuple[list[np.ndarray], np.ndarray]:
        geoms = np.asarray(self.gdf.geometry.values, dtype=object)
        parts, index = shapely.get_parts(geoms, return_index=True)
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
        """Row of ``gdf`` each entry of ``lines`` comes from."""
        return self._parts[1]

    @property
    def line_category(self) -> np.ndarray:
        """Category (road/link/special/service) of each entry of ``lines``."""
        return np.asarray(self.gdf["category"].to_numpy(dtype=object)[self.line_row], dtype=object)

    @property
    def line_highway(self) -> np.ndarray:
        """Highway value of each entry of ``lines`` (``None`` where the source had no tags)."""
        return np.asarray(self.gdf["highway"].to_numpy(dtype=object)[self.line_row], dtype=object)

    def __len__(self) -> int:
        return len(self.gdf)


def load_sdmap(path: str | Path) -> SDMap:
    """Open an SD-map store (GeoParquet) written by ``sdprior extract``."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"SD-map store not found: {path}")
    metadata = read_store_metadata(path)
    try:
        gdf = gpd.read_parquet(path)
    except Exception as exc:  # pyarrow/geopandas raise many types for foreign or corrupt files
        raise InputFileError(f"{path}: not a readable GeoParquet store ({str(exc).splitlines()[0]})") from None
    if "category" not in gdf.columns:
        gdf["category"] = "road"
    if "highway" not in gdf.columns:
        gdf["highway"] = None
    return SDMap(gdf, metadata, path, file_sha256(path))


def store_summary(sdmap: SDMap) -> dict[str, Any]:
    """Way count and kilometres per highway value and per category, bounds and metadata of a store."""
    gdf = sdmap.gdf
    length = gdf["length_m"] if "length_m" in gdf.columns else shapely.length(np.asarray(gdf.geometry.values))
    frame = gdf.assign(_km=np.asarray(length, dtype=float) / 1000.0)

    def per(column: str) -> dict[str, dict[str, float]]:
        keys = frame[column].astype(object).where(frame[column].notna(), "(none)")
        grouped = frame.groupby(keys)["_km"].agg(["count", "sum"])
        return {str(k): {"ways": int(r["count"]), "km": round(float(r["sum"]), 4)} for k, r in grouped.iterrows()}

    return {
        "path": str(sdmap.path) if sdmap.path else None,
        "ways": int(len(gdf)),
        "km": round(float(frame["_km"].sum()), 4),
        "bounds": [round(v, 3) for v in sdmap.bounds] if len(gdf) else None,
        "crs": gdf.crs.to_string() if gdf.crs is not None else None,
        "by_highway": per("highway"),
        "by_category": per("category"),
        "metadata": sdmap.metadata,
    }
