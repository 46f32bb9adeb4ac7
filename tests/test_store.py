"""SDMap values and the store format: parts aligned with rows, round trips, reading without geopandas."""

from __future__ import annotations

import dataclasses
import gc
import json
import subprocess
import sys
import weakref
from pathlib import Path

import geopandas as gpd
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
from conftest import REPO, one_line_message
from geopandas.testing import assert_geodataframe_equal

from sdprior.errors import ConfigError, InputFileError
from sdprior.store import SDMap, load_sdmap, read_store_metadata, write_sdmap_store


def mixed_gdf() -> gpd.GeoDataFrame:
    return gpd.GeoDataFrame(
        {"highway": ["a", "b", "c", "d"], "category": ["road", "link", "special", "service"]},
        geometry=[
            shapely.LineString([(0, 0), (1, 1)]),
            shapely.LineString(),
            shapely.MultiLineString([[(5, 5), (6, 6)], [(7, 7), (8, 8), (9, 9)]]),
            shapely.LineString([(2, 2), (3, 3)]),
        ],
    )


def test_parts_of_empty_and_multi_geometries_keep_their_rows():
    sdmap = SDMap.from_gdf(mixed_gdf())
    assert [len(line) for line in sdmap.lines] == [2, 2, 3, 2]
    assert list(sdmap.line_row) == [0, 2, 2, 3]
    assert list(sdmap.line_category) == ["road", "special", "special", "service"]
    assert list(sdmap.line_highway) == ["a", "c", "c", "d"]
    assert np.array_equal(sdmap.lines[3], [[2, 2], [3, 3]])


def test_sdmap_is_a_frozen_value_keyed_by_identity():
    sdmap = SDMap.from_lines([[[0.0, 0.0], [10.0, 0.0]]], ["link"], city="x")
    with pytest.raises(dataclasses.FrozenInstanceError):
        sdmap.path = None  # type: ignore[misc]
    twin = dataclasses.replace(sdmap)
    assert sdmap != twin and hash(sdmap) != hash(twin) and sdmap == sdmap
    cache: weakref.WeakKeyDictionary[SDMap, int] = weakref.WeakKeyDictionary()
    cache[sdmap], cache[twin] = 1, 2
    assert len(cache) == 2
    del twin
    gc.collect()
    assert list(cache.values()) == [1]


def test_constructor_checks_its_arguments():
    with pytest.raises(TypeError, match="from_gdf"):
        SDMap(mixed_gdf(), None)  # type: ignore[arg-type]
    sdmap = SDMap.from_gdf(mixed_gdf())
    with pytest.raises(ConfigError, match="attributes: 4 rows for 3 geometries"):
        SDMap(sdmap.geometry[:3], sdmap.attributes)


def test_write_and_load_round_trip(tmp_path):
    sdmap = SDMap.from_lines([np.array([[0.0, 0.0], [10.0, 0.0]])], ["link"], city="x", crs="EPSG:32617")
    path = tmp_path / "s.parquet"
    written = write_sdmap_store(sdmap, path)
    loaded = load_sdmap(path)
    assert written.path == path == loaded.path and written.sha256 == loaded.sha256 and len(loaded.sha256) == 64
    assert loaded.city == "x" and loaded.gdf.crs.to_epsg() == 32617 and list(loaded.line_category) == ["link"]
    assert read_store_metadata(path) == {"city": "x", "clip_bounds": None}
    assert loaded.to_dict()["crs"] == "EPSG:32617" and loaded.to_dict()["km"] == 0.01
    assert sdmap.path is None and sdmap.sha256 is None  # the in-memory map is unchanged
    assert [p.name for p in tmp_path.iterdir()] == ["s.parquet"]


def test_loaded_gdf_equals_geopandas_reading(boston_store):
    """The store read by pyarrow + shapely gives the very GeoDataFrame geopandas reads."""
    ours = load_sdmap(boston_store).gdf
    theirs = gpd.read_parquet(boston_store)
    assert list(ours.columns) == list(theirs.columns) and list(ours.dtypes) == list(theirs.dtypes)
    assert ours.crs == theirs.crs
    assert_geodataframe_equal(ours, theirs)


def test_a_map_without_category_or_highway_gets_them_and_round_trips(tmp_path):
    gdf = gpd.GeoDataFrame({"kind": ["x", "y"]}, geometry=[shapely.LineString([(0, 0), (1, 0)])] * 2, crs="EPSG:3857")
    written = write_sdmap_store(SDMap.from_gdf(gdf, {"city": "x"}), tmp_path / "f.parquet")
    sdmap = load_sdmap(written.path)
    assert sdmap.metadata == {"city": "x"} and sdmap.city == "x"
    assert list(sdmap.line_category) == ["road", "road"] and list(sdmap.line_highway) == [None, None]
    assert sdmap.to_dict()["by_highway"] == {"(none)": {"ways": 2, "km": 0.002}}


def test_a_foreign_geoparquet_is_not_a_store(tmp_path):
    """GeoParquet files sdprior did not write are refused by name, with the command that makes a store."""
    lines = tmp_path / "lines.parquet"
    gpd.GeoDataFrame({"kind": ["x"]}, geometry=[shapely.LineString([(0, 0), (1, 0)])], crs="EPSG:4326").to_parquet(
        lines
    )
    for read in (load_sdmap, read_store_metadata):
        with pytest.raises(
            InputFileError, match="GeoParquet file of LineString geometries without sdprior metadata"
        ) as info:
            read(lines)
        assert f"'sdprior extract --city NAME --osm {lines}'" in one_line_message(info)
    points = tmp_path / "points.parquet"
    gpd.GeoDataFrame({"a": [1]}, geometry=[shapely.Point(0, 0)], crs="EPSG:4326").to_parquet(points)
    with pytest.raises(InputFileError, match="GeoParquet file of Point geometries .a store holds lines., not an SD"):
        load_sdmap(points)


def test_a_store_with_undeclared_non_line_geometries_or_missing_columns_is_refused(tmp_path):
    path = tmp_path / "s.parquet"
    write_sdmap_store(SDMap.from_lines([[[0.0, 0.0], [1.0, 0.0]]], city="x"), path)
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    geo = json.loads(meta[b"geo"])
    geo["columns"]["geometry"]["geometry_types"] = []  # GeoParquet allows "unknown"
    points = table.set_column(
        table.column_names.index("geometry"), "geometry", pa.array([shapely.to_wkb(shapely.Point(1, 2))])
    )
    pq.write_table(points.replace_schema_metadata(meta | {b"geo": json.dumps(geo).encode()}), path)
    with pytest.raises(InputFileError, match="with 1 Point geometries"):
        load_sdmap(path)
    pq.write_table(table.drop_columns(["category"]).replace_schema_metadata(meta), path)
    with pytest.raises(InputFileError, match="without the column.s. category, not an SD-map store"):
        read_store_metadata(path)
    pq.write_table(table.replace_schema_metadata(meta | {b"sdprior": b"[1, 2"}), path)
    with pytest.raises(InputFileError, match="sdprior metadata is corrupt"):
        load_sdmap(path)


def test_transformed_moves_geometry_and_lengths(boston_sdmap):
    moved = boston_sdmap.transformed(lambda xy: 2.0 * xy + 5.0, metadata={"city": "scaled"})
    assert moved.city == "scaled" and moved.path is None and len(moved) == len(boston_sdmap)
    np.testing.assert_allclose(moved.lines[0], 2.0 * boston_sdmap.lines[0] + 5.0)
    np.testing.assert_allclose(moved.column("length_m"), 2.0 * boston_sdmap.column("length_m"))
    assert boston_sdmap.city == "boston-seaport"  # the original is untouched


def test_to_dict_summary(boston_sdmap):
    summary = boston_sdmap.to_dict()
    assert summary["ways"] == 372 and summary["km"] == pytest.approx(34.471, abs=5e-4)
    assert summary["by_highway"]["secondary"]["ways"] == 182
    assert summary["by_category"] == {
        "link": {"ways": 7, "km": summary["by_category"]["link"]["km"]},
        "road": {"ways": 365, "km": summary["by_category"]["road"]["km"]},
    }
    assert sum(row["ways"] for row in summary["by_highway"].values()) == 372
    assert summary["metadata"]["city"] == "boston-seaport" and len(summary["bounds"]) == 4
    json.dumps(summary)  # JSON-friendly as it is


def test_loading_a_store_imports_neither_geopandas_nor_pandas(boston_store):
    code = (
        "import sys; from sdprior.store import load_sdmap; m = load_sdmap(sys.argv[1]); m.lines; m.line_category; "
        "print(len(m), [k for k in ('geopandas', 'pandas', 'pyproj') if k in sys.modules])"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(boston_store)], capture_output=True, text=True, cwd=REPO, check=True
    )
    assert done.stdout.split() == ["372", "[]"]


def test_not_a_store(tmp_path):
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet at all")
    with pytest.raises(InputFileError, match="bad.parquet: not a Parquet file, not an SD-map store"):
        load_sdmap(bad)
    with pytest.raises(InputFileError, match="not found"):
        load_sdmap(tmp_path / "missing.parquet")
    with pytest.raises(InputFileError, match="is a directory, not an SD-map store"):
        read_store_metadata(tmp_path)
    plain = tmp_path / "plain.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), plain)
    with pytest.raises(InputFileError, match=r"a Parquet table \(x\) without geometry, not an SD-map store") as info:
        load_sdmap(plain)
    assert "sdprior extract --city NAME --osm FILE" in one_line_message(info)


def test_a_truncated_store(tmp_path, boston_store):
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(boston_store.read_bytes()[:5000])
    with pytest.raises(InputFileError, match="cut.parquet: a truncated Parquet file; if it was a store, extract it"):
        load_sdmap(cut)


def test_a_rewrite_removes_what_killed_writes_left_but_not_what_live_ones_hold(tmp_path):
    import fcntl

    target = tmp_path / "s.parquet"

    def staging(name: str) -> Path:  # what a write of `target` killed half-way leaves (AtomicOutputs)
        directory = tmp_path / f".s.parquet.{name}.partial"
        directory.mkdir()
        (directory / ".lock").write_bytes(b"")
        (directory / "s.parquet").write_bytes(b"half a store")
        return directory

    killed, live = staging("k1ll3d"), staging("l1v3")
    with open(live / ".lock", "rb") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)  # its writer is still running
        write_sdmap_store(SDMap.from_lines([[[0.0, 0.0], [1.0, 0.0]]], city="x"), target)
        assert sorted(p.name for p in tmp_path.iterdir()) == [live.name, "s.parquet"] and not killed.exists()
    write_sdmap_store(load_sdmap(target), target)  # that writer has gone: what it left is removed now
    assert [p.name for p in tmp_path.iterdir()] == ["s.parquet"] and load_sdmap(target).city == "x"
