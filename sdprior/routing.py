"""City -> SD-map store routing: which store serves each sample of a pose set.

Samples carry the city their source names (a nuScenes location, an AV2 city code, a pose file's
``city`` column), possibly as an alias (``boston``, ``pit``). :func:`canonical_cities` replaces each by
its registry name, :func:`resolve_stores` picks the store of every city in use (stores given, cities
given, else the samples' own cities) and checks they match the samples, and :func:`rows_by_store`
groups the sample rows by the store that serves them. A city's store is found in the data directory
by :func:`city_store` (its rule: the default-options store, else the only store of the city, else an
error listing them).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import ConfigError, InputFileError

if TYPE_CHECKING:
    from .cities import City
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


class StoreChoiceWarning(UserWarning):
    """``cities=NAME`` uses a store other than the city's default-options one, or others of the city exist."""


def store_choice(city: str | City, cities_file: str | Path | None = None) -> tuple[Path | None, str | None]:
    """(store, note): the store of ``city`` in the data directory that ``cities=[city]`` uses, by the rule
    of :func:`city_store`, and what to tell the user about the choice (``None``: nothing to say).

    ``(None, None)`` when the data directory has no store of the city; :class:`ConfigError` when it has
    several extracted with non-default options and no default-options one. Builds nothing.
    """
    from .cities import get_city
    from .osm.extract import data_dir_stores

    city_obj = get_city(city, cities_file)
    default, others = data_dir_stores(city_obj)
    name = city_obj.name
    if default is not None:
        if not others:
            return default, None
        listed = ", ".join(f"{p.name} ({_options(p, city_obj)})" for p in others)
        return default, (
            f"city {name}: using its default-options store {default}; the same directory also has "
            f"{_count(len(others), 'store')} of {name} extracted with other options ({listed}): "
            "pass --sdmap STORE to use one of them"
        )
    if len(others) == 1:
        (only,) = others
        return only, (
            f"city {name}: using {only} (extracted with {_options(only, city_obj)}), the only store of {name} "
            f"in {only.parent} (there is no default-options store {name}.parquet)"
        )
    if others:
        listed = ", ".join(f"{p.name} ({_options(p, city_obj)})" for p in others)
        raise ConfigError(
            f"{len(others)} stores of {name} in {others[0].parent} and no default-options one: {listed}; "
            "give the one to use with sdmaps=STORE"
        )
    return None, None


def city_store(city: str | City, cities_file: str | Path | None = None) -> Path:
    """The SD-map store ``cities=[city]`` uses; the rule, in ``<data dir>/sdmaps/``:

    1. the city's default-options store ``<city>.parquet`` (what ``sdprior extract --city NAME`` writes
       with every option at its default) when it exists; a :class:`StoreChoiceWarning` names the city's
       other stores there, if any;
    2. else the one store of the city extracted with other options (``<city>-<config hash>.parquet``),
       with a :class:`StoreChoiceWarning` naming it and its options;
    3. several such stores and no default-options one: :class:`ConfigError` listing them (pass the one
       to use with ``sdmaps=STORE``);
    4. no store: the default-options store built from the embedded data (boston-seaport), else
       :class:`~sdprior.errors.InputFileError` saying how to extract one there.
    """
    from .cities import get_city
    from .osm.extract import default_store, embedded_osm_path
    from .settings import default_store_path

    path, note = store_choice(city, cities_file)
    if note:
        warnings.warn(note, StoreChoiceWarning, stacklevel=2)
    if path is not None:
        return path
    name = get_city(city, cities_file).name
    if embedded_osm_path(name) is None:
        raise InputFileError(
            f"no SD-map store of {name!r} in {default_store_path(name).parent}; build one there with "
            f"'sdprior extract --city {name} --osm FILE' or pass --sdmap STORE"
        )
    return default_store(name, cities_file)


def _options(path: Path, city: City) -> str:
    from .osm.extract import describe_options
    from .store import read_store_metadata

    return describe_options(read_store_metadata(path), city)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def resolve_stores(
    sample_cities: Sequence[str | None],
    sdmaps: Sequence[str | Path] | None = None,
    cities: Sequence[str] | None = None,
    cities_file: str | Path | None = None,
) -> dict[str | None, Path]:
    """City -> store path serving the samples of ``sample_cities`` (registry names, see
    :func:`canonical_cities`).

    ``sdmaps``: store files (their city is read from their metadata; ``None`` when unrecorded; two
    stores of one city are an error); ``cities``: city names whose store :func:`city_store` picks
    (built from the embedded data on first use where there is some). With neither, the stores of the
    samples' own cities. Raises :class:`~sdprior.errors.InputFileError` for a missing store or a file
    that is not one and :class:`~sdprior.errors.ConfigError` when no store is known, two stores serve
    one city, or a sample's city has no store while others do.
    """
    from .cities import get_city
    from .store import read_store_metadata

    stores: dict[str | None, Path] = {}
    for path in sdmaps or ():
        city = read_store_metadata(path).get("city")
        if city in stores and Path(path) != stores[city]:
            what = f"stores of {city!r}" if city else "stores without a recorded city"
            raise ConfigError(f"{stores[city]} and {path} are both {what}; give one sdmaps=STORE per city")
        stores[city] = Path(path)
    known_cities = [c for c in sample_cities if c]
    for name in list(cities or ()) or ([] if stores else sorted(set(known_cities))):
        registered = get_city(name, cities_file)
        if registered.name not in stores:
            stores[registered.name] = city_store(registered)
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
