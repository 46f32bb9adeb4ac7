"""SD vectors as a vector-schema frame (role ``"sd"``): what ``sdprior rasterize --vectors`` writes.

One row per clipped piece, sample by sample in pose order, then way by way in store order:

``sample_id`` the sample; ``class`` its SD category (road, link, special, service); ``geometry`` the piece in
the ego frame of the pose it was drawn at (misalignment noise applied, as the raster's), x forward, y left,
metres, in the way's point order; ``geometry_city`` the same piece in the city frame (the store's own
coordinates); ``city``; then the attributes named as in the store, for a person: ``highway``, ``lanes``,
``layer``, ``bridge``, ``tunnel`` as the store holds them (null where OSM has no value) and ``oneway``
normalised to the piece's drawing direction (``forward``, ``backward``, ``both``, null); and for a
program the integer codes of :data:`~sdprior.vectors.sd.SD_ATTRIBUTES` as ``<name>_code`` (int8, 0 =
unknown; vocabulary :data:`~sdprior.vectors.sd.SD_VOCABULARY`, its version in the file metadata).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CityError, ConfigError
from ..grid import EgoGrid, PoseNoise
from ..poses.check import as_poses
from .io import Element, vectors_frame
from .schema import SD_CLASSES, VECTORS_ATTR
from .sd import SD_ATTRIBUTES, SD_VOCABULARY_VERSION, attribute_codes, clip_patches, decode_attribute

if TYPE_CHECKING:
    import geopandas as gpd

#: the attribute columns written as the store holds them (``oneway`` is written normalised)
RAW_COLUMNS: tuple[str, ...] = ("highway", "lanes", "layer", "bridge", "tunnel")


def code_column(name: str) -> str:
    """The column of attribute ``name``'s integer codes: ``<name>_code``."""
    return f"{name}_code"


def _known_city(name: str | None) -> str | None:
    if not name:
        return None
    from ..cities import get_city

    try:
        return get_city(name).name
    except CityError:
        return None


def sd_vectors_frame(
    groups: Mapping[Any, np.ndarray],
    poses: Any,
    sample_ids: Sequence[str],
    grid: EgoGrid,
    noise: PoseNoise | None = None,
    cities: Sequence[str | None] | None = None,
) -> gpd.GeoDataFrame:
    """The SD-vector frame of ``poses`` (N, 3: city x, y metres, yaw degrees) named ``sample_ids``.

    ``groups`` maps each SD map (an :class:`~sdprior.store.SDMap` or a store path) to the pose rows it
    serves (every row in one group), as :func:`sdprior.raster.stream.stream_sd_rasters` takes them; a
    row's noise is seeded by its row number, so the pieces are those of the raster that function
    draws. ``cities``: each row's city (for ``geometry_city``'s CRS; default the store's city).
    """
    import pandas as pd

    from ..store import load_sdmap

    pose_array = as_poses(poses)
    ids = [str(s) for s in sample_ids]
    if len(ids) != len(pose_array):
        raise ConfigError(f"sample_ids: {len(ids)} ids for {len(pose_array)} poses")
    if len(set(ids)) != len(ids):
        raise ConfigError(
            f"sample_ids must be unique; {next(s for s in ids if ids.count(s) > 1)!r} names several poses"
        )
    noise = noise if noise is not None else PoseNoise()
    elements: list[list[Element]] = [[] for _ in ids]
    raw: list[list[dict[str, Any]]] = [[] for _ in ids]
    drawn = np.array(pose_array, copy=True)
    city_of: list[str | None] = list(cities) if cities is not None else [None] * len(ids)
    for source, rows in groups.items():
        sdmap = load_sdmap(source) if isinstance(source, (str, bytes)) or hasattr(source, "__fspath__") else source
        rows = np.asarray(rows, dtype=np.int64)
        patches, moved = clip_patches(sdmap, pose_array[rows], grid, noise, rows)
        drawn[rows] = moved
        codes = attribute_codes(sdmap)
        columns = {name: sdmap.column(name) for name in RAW_COLUMNS}
        store_city = _known_city(getattr(sdmap, "city", None))
        for row, (pieces, ways) in zip(rows.tolist(), patches):
            city_of[row] = _known_city(city_of[row]) or store_city
            for piece, way in zip(pieces, ways.tolist()):
                category = int(codes[way, 0])
                elements[row].append((SD_CLASSES[category - 1] if category else "special", piece))
                values: dict[str, Any] = {name: columns[name][way] for name in RAW_COLUMNS}
                values["codes"] = codes[way]
                raw[row].append(values)
    samples = {sid: elements[k] for k, sid in enumerate(ids)}
    frame = vectors_frame(
        samples,
        role="sd",
        poses={sid: tuple(p) for sid, p in zip(ids, drawn.tolist())},
        cities={sid: c for sid, c in zip(ids, city_of)},
        range_m=grid.range_m,
    )
    flat = [values for row in raw for values in row]
    codes_all = np.array([v["codes"] for v in flat], dtype=np.int64).reshape(len(flat), len(SD_ATTRIBUTES))
    for name in RAW_COLUMNS:
        column = [v[name] for v in flat]
        if name in ("lanes", "layer"):
            frame[name] = pd.array([None if _nan(v) else int(v) for v in column], dtype="Int16")
        else:
            frame[name] = pd.Series([None if _nan(v) else str(v) for v in column], dtype=object)
    frame["oneway"] = pd.Series(decode_attribute("oneway", codes_all[:, SD_ATTRIBUTES.index("oneway")]), dtype=object)
    for k, name in enumerate(SD_ATTRIBUTES):
        frame[code_column(name)] = codes_all[:, k].astype(np.int8)
    meta = dict(frame.attrs[VECTORS_ATTR])
    meta.update(
        {
            "vocabulary_version": SD_VOCABULARY_VERSION,
            "attributes": list(SD_ATTRIBUTES),
            "noise": noise.to_dict(),
            "resolution": grid.resolution,
        }
    )
    frame.attrs[VECTORS_ATTR] = meta
    return frame


def _nan(value: object) -> bool:
    return value is None or (isinstance(value, float) and np.isnan(value))
