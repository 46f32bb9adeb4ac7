"""City -> SD-map store routing: which store serves each sample of a pose set.

Samples carry the city their source names (a nuScenes location, an AV2 city code, a pose file's
``city`` column), possibly as an alias (``boston``, ``pit``). :func:`canonical_cities` replaces each by
its registry name, :func:`resolve_stores` picks the store of every city in use (stores given, cities
given, else the samples' own cities' default stores) and checks they match the samples, and
:func:`rows_by_store` groups the sample rows by the store that serves them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import ConfigError, InputFileError

if TYPE_CHECKING:
    from .poses.poseset import PoseSet


def canonical_cities(pose_set: PoseSet, cities_file: str | Path | None = None) -> PoseSet:
    """A copy of ``pose_set`` whose cities are registry names (aliases such as ``boston`` or ``pit``
    resolved, empty cells -> ``None``), so that every later lookup compares like with like.

    ``cities_file``: a TOML or JSON file of user-defined cities. Unknown cities raise
    :class:`~sdprior.errors.CityError`.
    """
    from .cities import load_registry

    registry = load_registry(cities_file)
    names = {city: registry.get(city).name for city in {c for c in pose_set.cities if c}}
    return dataclasses.replace(pose_set, cities=[names.get(c) if c else None for c in pose_set.cities])


def resolve_stores(
    sample_cities: Sequence[str | None],
    sdmaps: Sequence[str | Path] | None = None,
    cities: Sequence[str] | None = None,
    cities_file: str | Path | None = None,
) -> dict[str | None, Path]:
    """City -> store path serving the samples of ``sample_cities`` (registry names, see
    :func:`canonical_cities`).

    ``sdmaps``: store files (their city is read from their metadata; ``None`` when unrecorded);
    ``cities``: city names whose default store is used (built from the embedded data on first use
    where there is some). With neither, the default stores of the samples' own cities. Raises
    :class:`~sdprior.errors.InputFileError` for a missing store and :class:`~sdprior.errors.ConfigError`
    when no store is known or a sample's city has no store while others do.
    """
    from .cities import get_city
    from .osm.extract import default_store
    from .store import read_store_metadata

    stores: dict[str | None, Path] = {}
    for path in sdmaps or ():
        if not Path(path).is_file():
            raise InputFileError(f"SD-map store not found: {path}")
        stores[read_store_metadata(path).get("city")] = Path(path)
    known_cities = [c for c in sample_cities if c]
    for name in list(cities or ()) or ([] if stores else sorted(set(known_cities))):
        registered = get_city(name, cities_file)
        stores[registered.name] = default_store(registered)
    if not stores:
        raise ConfigError("no SD map: give sdmaps=STORE or cities=NAME (the poses do not say their city)")
    known = {c for c in stores if c is not None}
    for city in known_cities:
        if known and city not in known and None not in stores:
            raise ConfigError(
                f"the samples are in {city!r} but the SD map is for {', '.join(sorted(known))}; "
                f"give the store of {city!r} (e.g. cities={city})"
            )
    return stores


def rows_by_store(stores: dict[str | None, Path], cities: Sequence[str | None]) -> dict[Path, np.ndarray]:
    """Row indices (int64) of the samples each store serves: the store of the sample's city, else the
    single store given (samples without a city). :func:`resolve_stores` has checked the cities match."""
    groups: dict[Path, list[int]] = {}
    single = next(iter(stores.values())) if len(stores) == 1 else stores.get(None)
    for row, city in enumerate(cities):
        store = stores.get(city, single) if city is not None else single
        if store is None:
            where = f"is in {city!r}, which has no store" if city else "has no city"
            raise ConfigError(f"sample row {row} {where} and several SD maps are in use; give its city")
        groups.setdefault(store, []).append(row)
    return {store: np.asarray(rows, dtype=np.int64) for store, rows in groups.items()}
