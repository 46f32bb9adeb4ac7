"""SDMap: line parts stay aligned with their rows and categories, whatever the geometries."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pytest
import shapely

from sdprior.errors import InputFileError
from sdprior.store import SDMap, load_sdmap, read_store_metadata, write_store


def test_parts_of_empty_and_multi_geometries_keep_their_rows():
    gdf = gpd.GeoDataFrame(
        {"highway": ["a", "b", "c", "d"], "category": ["road", "link", "special", "service"]},
        geometry=[
            shapely.LineString([(0, 0), (1, 1)]),
            shapely.LineString(),
            shapely.MultiLineString([[(5, 5), (6, 6)], [(7, 7), (8, 8), (9, 9)]]),
            shapely.LineString([(2, 2), (3, 3)]),
        ],
    )
    sdmap = SDMap(gdf)
    assert [len(line) for line in sdmap.lines] == [2, 2, 3, 2]
    assert list(sdmap.line_row) == [0, 2, 2, 3]
    assert list(sdmap.line_category) == ["road", "special", "special", "service"]
    assert np.array_equal(sdmap.lines[3], [[2, 2], [3, 3]])


def test_write_and_load_round_trip(tmp_path):
    sdmap = SDMap.from_lines([np.array([[0.0, 0.0], [10.0, 0.0]])], ["link"], city="x", crs="EPSG:32617")
    path = tmp_path / "s.parquet"
    write_store(sdmap.gdf, path, {"city": "x", "clip_bounds": None})
    loaded = load_sdmap(path)
    assert loaded.city == "x" and loaded.gdf.crs.to_epsg() == 32617 and list(loaded.line_category) == ["link"]
    assert read_store_metadata(path)["city"] == "x" and len(loaded.sha256) == 64


def test_not_a_store(tmp_path):
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet at all")
    with pytest.raises(InputFileError, match="not a readable GeoParquet"):
        load_sdmap(bad)
    with pytest.raises(InputFileError, match="not found"):
        load_sdmap(tmp_path / "missing.parquet")
