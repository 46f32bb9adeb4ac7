"""City -> store routing in the library (sdprior.routing): canonical city names, stores, rows per store."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import one_line_message

from sdprior.errors import CityError, ConfigError, InputFileError
from sdprior.osm.categories import resolve_categories
from sdprior.poses.poseset import PoseSet
from sdprior.routing import (
    StoreChoiceWarning,
    canonical_cities,
    city_store,
    resolve_stores,
    rows_by_store,
    store_choice,
)
from sdprior.store import SDMap, write_sdmap_store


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


# -- the city -> store rule (routing.city_store): the store the user made, or a clear word on which ---------


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    """A data directory of this test's own (stores of one test never meet another's)."""
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path / "data"))
    return tmp_path / "data" / "sdmaps"


def make_store(path: Path, city: str = "PIT", **options) -> Path:
    """A small store at ``path`` with the metadata an extraction of ``city`` with ``options`` records."""
    metadata = {
        "city": city,
        "preset": "pmapnet",
        "categories": list(resolve_categories(options.get("preset", "pmapnet"), options.get("include_service", False))),
        "include_service": False,
        "margin_m": 250.0,
        "frame": "utm-offset",
        "keep_tunnels": False,
    } | options
    sdmap = SDMap.from_lines([[[0.0, 0.0], [10.0, 0.0]]], city=city)
    write_sdmap_store(dataclasses.replace(sdmap, metadata=metadata), path)
    return path


def test_the_default_options_store_alone_is_used_silently(data_dir, recwarn):
    default = make_store(data_dir / "PIT.parquet")
    assert city_store("pit") == default and store_choice("PIT") == (default, None)
    assert not [w for w in recwarn if issubclass(w.category, StoreChoiceWarning)]


def test_the_only_store_made_with_other_options_is_used_and_named(data_dir):
    made = make_store(data_dir / "PIT-0123abcd.parquet", include_service=True)
    with pytest.warns(StoreChoiceWarning) as caught:
        assert city_store("PIT") == made
    (warning,) = caught
    assert str(warning.message) == (
        f"city PIT: using {made} (extracted with --include-service), the only store of PIT in {data_dir} "
        "(there is no default-options store PIT.parquet)"
    )
    with pytest.warns(StoreChoiceWarning):
        assert resolve_stores(["PIT"]) == {"PIT": made}  # the samples' own city, by the same rule


def test_several_stores_with_other_options_are_listed_not_guessed(data_dir):
    make_store(data_dir / "PIT-0123abcd.parquet", include_service=True)
    make_store(data_dir / "PIT-89abcdef.parquet", margin_m=100.0, preset="osm-roads")
    (data_dir / "PIT-ffffffff.parquet").write_text("not a store")  # a stray file is never chosen
    make_store(data_dir / "PIT-eeeeeeee.parquet", city="ATX")  # nor a store of another city
    with pytest.raises(ConfigError) as info:
        city_store("PIT")
    assert one_line_message(info) == (
        f"2 stores of PIT in {data_dir} and no default-options one: PIT-0123abcd.parquet (--include-service), "
        "PIT-89abcdef.parquet (--preset osm-roads --margin 100); give the one to use with sdmaps=STORE"
    )


def test_the_default_store_wins_and_the_others_are_named(data_dir):
    default = make_store(data_dir / "PIT.parquet")
    other = make_store(data_dir / "PIT-0123abcd.parquet", keep_tunnels=True)
    with pytest.warns(StoreChoiceWarning, match=r"using its default-options store .*PIT\.parquet; the same directory"):
        assert city_store("PIT") == default
    _, note = store_choice("PIT")
    assert f"1 store of PIT extracted with other options ({other.name} (--keep-tunnels))" in note


def test_no_store_builds_the_embedded_one_or_says_how_to_extract(data_dir):
    assert city_store("boston") == data_dir / "boston-seaport.parquet" and store_choice("boston")[1] is None
    with pytest.raises(InputFileError, match=r"no SD-map store of 'PIT' in .*sdprior extract --city PIT --osm FILE"):
        city_store("PIT")


def test_stores_given_must_be_stores_one_per_city(boston_store, tmp_path):
    import geopandas as gpd
    import shapely

    points = tmp_path / "points.parquet"
    gpd.GeoDataFrame(geometry=[shapely.Point(0, 0)], crs="EPSG:4326").to_parquet(points)
    with pytest.raises(InputFileError, match="GeoParquet file of Point geometries"):
        resolve_stores(["boston-seaport"], sdmaps=[points])
    twin = tmp_path / "twin.parquet"
    twin.write_bytes(boston_store.read_bytes())
    with pytest.raises(ConfigError, match="are both stores of 'boston-seaport'; give one sdmaps=STORE per city"):
        resolve_stores(["boston-seaport"], sdmaps=[boston_store, twin])
