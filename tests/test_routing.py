"""City -> store routing in the library (sdprior.routing): canonical city names, stores, rows per store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import one_line_message

from sdprior.errors import CityError, ConfigError, InputFileError
from sdprior.poses.poseset import PoseSet
from sdprior.routing import canonical_cities, resolve_stores, rows_by_store


def test_canonical_cities_resolve_aliases_without_touching_the_input():
    poses = PoseSet(np.zeros((4, 3)), ["boston", "pit", "", None], ["a", "b", "c", "d"])
    canonical = canonical_cities(poses)
    assert canonical.cities == ["boston-seaport", "PIT", None, None]
    assert canonical.sample_ids == poses.sample_ids and np.array_equal(canonical.poses, poses.poses)
    assert poses.cities == ["boston", "pit", "", None]  # a new value; the input is unchanged
    with pytest.raises(CityError):
        canonical_cities(PoseSet(np.zeros((1, 3)), ["atlantis"], ["x"]))


def test_stores_given_as_files_and_as_cities(boston_store):
    stores = resolve_stores(["boston-seaport"], sdmaps=[boston_store])
    assert stores == {"boston-seaport": Path(boston_store)}
    by_city = resolve_stores(["boston-seaport"], cities=["boston"])  # the default store, by alias
    assert list(by_city) == ["boston-seaport"] and by_city["boston-seaport"].is_file()
    assert resolve_stores(["boston-seaport", None]) == by_city  # the samples' own cities


def test_store_errors_name_the_parameters(boston_store, tmp_path):
    with pytest.raises(InputFileError, match="SD-map store not found"):
        resolve_stores([], sdmaps=[tmp_path / "none.parquet"])
    with pytest.raises(ConfigError, match="no SD map: give sdmaps=STORE or cities=NAME") as info:
        resolve_stores([None, None])
    one_line_message(info)
    with pytest.raises(ConfigError, match=r"samples are in 'PIT' but the SD map is for boston-seaport.*cities=PIT"):
        resolve_stores(["PIT"], sdmaps=[boston_store])


def test_rows_by_store():
    a, b = Path("a.parquet"), Path("b.parquet")
    groups = rows_by_store({"x": a, "y": b}, ["y", "x", "y"])
    assert {k: v.tolist() for k, v in groups.items()} == {b: [0, 2], a: [1]}
    assert all(v.dtype == np.int64 for v in groups.values())
    single = rows_by_store({None: a}, [None, "x"])  # one store serves samples of any or no city
    assert single[a].tolist() == [0, 1]
    with pytest.raises(ConfigError, match="sample row 1 has no city and several SD maps are in use"):
        rows_by_store({"x": a, "y": b}, ["x", None])
    with pytest.raises(ConfigError, match="sample row 0 is in 'z', which has no store"):
        rows_by_store({"x": a, "y": b}, ["z"])
