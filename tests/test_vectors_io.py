"""The vector-map files: schema checks, GeoParquet round trip with its CRS, ground truth from the HD maps."""

from __future__ import annotations

import json

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
import shapely
from conftest import BOSTON_MAP, NUSCENES_ROOT
from hypothesis import given
from hypothesis import strategies as st
from vector_helpers import av2_gt, nuscenes_gt, seg

from sdprior.cities import get_city
from sdprior.classes import CLASSES
from sdprior.errors import ConfigError, InputFileError
from sdprior.vectors import (
    VECTOR_CLASSES,
    VECTORS_ATTR,
    check_vectors,
    ego_to_city,
    read_vectors,
    vectors_frame,
    write_vectors,
)


def test_classes_are_the_raster_channels():
    assert VECTOR_CLASSES == CLASSES == ("divider", "ped_crossing", "boundary")


def _pred():
    return vectors_frame(
        {"s0": [("divider", seg(0, 10), 0.9), (2, [[0, 1], [3, 4], [5, 1]], 0.2)], "s1": []},
        poses={"s0": (100.0, 50.0, 30.0), "s1": (0.0, 0.0, 0.0)},
        cities="boston",
    )


def test_geoparquet_round_trip_keeps_crs_rows_and_empty_samples(tmp_path):
    path = write_vectors(tmp_path / "pred.parquet", _pred())
    raw = gpd.read_parquet(path)  # plain GeoPandas: QGIS reads the same file
    assert list(raw.columns) == ["sample_id", "class", "score", "geometry", "geometry_city", "city"]
    assert raw.crs is None  # the ego frame has no CRS
    assert raw["geometry_city"].crs == get_city("boston-seaport").crs()
    assert raw["city"].tolist() == ["boston-seaport"] * 2
    assert raw.attrs[VECTORS_ATTR]["sample_ids"] == ["s0", "s1"]  # s1 has no row but is a sample
    back = read_vectors(path, "pred")
    assert back["class"].tolist() == ["divider", "boundary"]
    assert back["score"].tolist() == [0.9, 0.2]
    assert shapely.equals_exact(back.geometry.array, _pred().geometry.array, tolerance=0).all()
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_city_geometry_is_the_pose_transform_of_the_ego_geometry():
    frame = _pred()
    ego = shapely.get_coordinates(frame.geometry.array[1])
    city = shapely.get_coordinates(frame["geometry_city"].array[1])
    np.testing.assert_allclose(city, ego_to_city(ego, (100.0, 50.0, 30.0)))
    # x forward at yaw 30 degrees points 30 degrees north of east
    np.testing.assert_allclose(ego_to_city(np.array([[1.0, 0.0]]), (0, 0, 30))[0], [np.cos(np.pi / 6), 0.5])


@given(
    st.floats(-1e4, 1e4),
    st.floats(-1e4, 1e4),
    st.floats(-720, 720),
    st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=2, max_size=6),
)
def test_ego_to_city_is_a_rigid_motion(x, y, yaw, pts):
    ego = np.asarray(pts, dtype=np.float64)
    city = ego_to_city(ego, (x, y, yaw))
    d_ego = np.linalg.norm(ego[:, None] - ego[None], axis=-1)
    d_city = np.linalg.norm(city[:, None] - city[None], axis=-1)
    np.testing.assert_allclose(d_city, d_ego, atol=1e-6)


def test_several_cities_give_wgs84(tmp_path):
    frame = vectors_frame(
        {"a": [("divider", seg(0, 1))], "b": [("divider", seg(0, 1))]},
        poses={"a": (0, 0, 0), "b": (0, 0, 0)},
        cities={"a": "boston-seaport", "b": "singapore-onenorth"},
    )
    back = gpd.read_parquet(write_vectors(tmp_path / "gt.parquet", frame))
    assert back["geometry_city"].crs.to_epsg() == 4326
    lon, lat = shapely.get_coordinates(back["geometry_city"].array[0])[0]
    assert abs(lat - 42.3368) < 1e-3 and abs(lon + 71.0579) < 1e-3  # the Boston map's origin


def test_unknown_city_gives_a_city_geometry_without_crs():
    frame = vectors_frame({"a": [("divider", seg(0, 1))]}, poses={"a": (5, 5, 90)})
    assert frame["geometry_city"].crs is None
    np.testing.assert_allclose(shapely.get_coordinates(frame["geometry_city"].array[0]), [[5, 5], [5, 6]])


@pytest.mark.parametrize(
    "samples, message",
    [
        ({"a": [("lane", seg(0, 1))]}, "unknown class 'lane'"),
        ({"a": [("divider", [[0, 0]])]}, "K >= 2"),
        ({"a": [("divider", [[0, 0], [np.nan, 1]])]}, "finite"),
        ({"a": [("divider", seg(0, 1), 0.5), ("divider", seg(0, 1))]}, "every element has a score"),
        ({"a": [("divider",)]}, "an element is"),
    ],
)
def test_vectors_frame_refuses_bad_elements(samples, message):
    with pytest.raises(ConfigError, match=message):
        vectors_frame(samples)


def _write_raw(path, frame):
    frame.to_parquet(path)
    return path


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize(
    "mutate, role, message",
    [
        (lambda f: f.drop(columns="score"), "pred", "missing column.*score.*need a score"),
        (lambda f: f.drop(columns="class"), "gt", "missing column.*class"),
        (lambda f: f.assign(**{"class": ["divider", "lane"]}), "gt", "unknown class 'lane' in 1 row"),
        (lambda f: f.assign(score=[0.5, np.nan]), "pred", "score must be a finite number: 1 row"),
        (lambda f: f.assign(sample_id=[1, 2]), "gt", "'sample_id' must hold strings"),
        (
            lambda f: f.set_geometry(gpd.GeoSeries([shapely.Point(0, 0), f.geometry.array[1]])),
            "gt",
            "LineStrings of at least 2 points: 1 row.*Point",
        ),
        (
            lambda f: f.set_geometry(
                gpd.GeoSeries([shapely.multilinestrings([seg(0, 1), seg(2, 3)]), f.geometry.array[1]])
            ),
            "gt",
            "MultiLineString",
        ),
        (
            lambda f: f.set_geometry(gpd.GeoSeries([shapely.linestrings([[0, 0], [np.nan, 1]]), f.geometry.array[1]])),
            "gt",
            "NaN or infinite coordinates in 1 row",
        ),
        (lambda f: f.set_geometry(gpd.GeoSeries([None, f.geometry.array[1]])), "gt", "None"),
    ],
)
def test_read_vectors_refuses_each_bad_input_in_one_line(tmp_path, mutate, role, message):
    frame = mutate(_pred().drop(columns=["geometry_city", "city"]))
    path = _write_raw(tmp_path / "bad.parquet", gpd.GeoDataFrame(frame))
    with pytest.raises(InputFileError, match=message) as err:
        read_vectors(path, role)
    assert "\n" not in str(err.value) and "bad.parquet" in str(err.value)


def test_read_vectors_refuses_files_that_are_not_geoparquet(tmp_path):
    text = tmp_path / "notes.parquet"
    text.write_text("sample_id,class\n")
    with pytest.raises(InputFileError, match="not a Parquet file"):
        read_vectors(text, "gt")
    plain = tmp_path / "plain.parquet"
    pd.DataFrame({"sample_id": ["a"], "class": ["divider"]}).to_parquet(plain)
    with pytest.raises(InputFileError, match="without GeoParquet metadata"):
        read_vectors(plain, "gt")
    with pytest.raises(InputFileError, match="not found"):
        read_vectors(tmp_path / "missing.parquet", "gt")
    with pytest.raises(InputFileError, match="role must be"):
        check_vectors(_pred(), "truth")


def test_a_file_of_another_tool_without_our_metadata_has_its_rows_samples(tmp_path):
    frame = gpd.GeoDataFrame(
        {"sample_id": ["b", "a", "b"], "class": ["divider"] * 3}, geometry=[shapely.linestrings(seg(0, 1))] * 3
    )
    back = read_vectors(_write_raw(tmp_path / "other.parquet", frame), "gt")
    from sdprior.vectors import sample_order

    assert sample_order(back) == ["b", "a"]


def test_write_refuses_an_invalid_frame_and_leaves_no_file(tmp_path):
    frame = _pred().assign(score=[0.1, np.inf])
    with pytest.raises(InputFileError, match="finite"):
        write_vectors(tmp_path / "x.parquet", frame)
    assert not list(tmp_path.iterdir())


def test_gt_vectors_are_the_map_lines_cut_to_the_patch():
    gt = nuscenes_gt()
    assert gt.attrs[VECTORS_ATTR]["role"] == "gt" and "score" not in gt.columns
    assert len(gt.attrs[VECTORS_ATTR]["sample_ids"]) == 70
    xy = shapely.get_coordinates(gt.geometry.array)
    assert np.abs(xy[:, 0]).max() <= 30 + 1e-9 and np.abs(xy[:, 1]).max() <= 15 + 1e-9
    assert set(gt["class"]) == set(CLASSES)
    assert (gt["city"] == "boston-seaport").all()
    assert gt["geometry_city"].crs == get_city("boston-seaport").crs()
    # each element lies on a map line of its class: its city-frame points are on the map's polylines
    from sdprior.hdmap import load_hdmap

    hd = load_hdmap(BOSTON_MAP)
    for cls in CLASSES:
        mine = gt[gt["class"] == cls]
        lines = shapely.multilinestrings([shapely.linestrings(a) for a in hd.class_lines[cls]])
        pts = shapely.points(shapely.get_coordinates(mine["geometry_city"].array))
        assert shapely.distance(pts, lines).max() < 1e-6


def test_a_cut_outline_is_one_element_wherever_its_ring_starts():
    """A ring cut by the patch edge is also split at its first vertex by the intersection; the two parts
    that meet there are one element (MapTR's / P-MapNet's linemerge of a clipped exterior), for any start."""
    from types import SimpleNamespace

    from sdprior.grid import EgoGrid
    from sdprior.vectors.gt import clipped_ego_lines

    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    grid = EgoGrid.make((10.0, 10.0), 0.5)  # the pose at (0, 5) sees the square's left half
    for start in range(4):
        ring = np.roll(square, -start, axis=0)
        hd = SimpleNamespace(class_lines={"boundary": [np.vstack([ring, ring[:1]])]})
        (elements,) = clipped_ego_lines(hd, [[0.0, 5.0, 0.0]], grid)
        assert len(elements) == 1
        line = shapely.linestrings(elements[0][1])
        expected = shapely.linestrings([[5.0, 5.0], [0.0, 5.0], [0.0, -5.0], [5.0, -5.0]])
        assert shapely.equals(line, expected)
    # two separate outlines that touch stay two elements
    left = np.array([[-4.0, 4.0], [-1.0, 4.0], [-1.0, 6.0], [-4.0, 6.0], [-4.0, 4.0]])
    right = left + [3.0, 0.0]
    hd = SimpleNamespace(class_lines={"ped_crossing": [left, right]})
    (elements,) = clipped_ego_lines(hd, [[0.0, 5.0, 0.0]], grid)
    assert len(elements) == 2


def test_gt_vectors_on_the_av2_log():
    gt = av2_gt()
    assert gt["geometry_city"].crs == get_city("PIT").crs() and len(gt) > 200
    assert len(gt.attrs[VECTORS_ATTR]["sample_ids"]) == 40


def test_cli_gt_vectors_writes_geoparquet(tmp_path, capsys):
    from cli.sdprior import main

    out = tmp_path / "gt.parquet"
    tokens = pd.read_csv(NUSCENES_ROOT / "fixture_poses.csv")["sample_id"][:3]
    argv = ["gt", "--dataroot", str(NUSCENES_ROOT), "--range", "60x30", "--vectors", str(out)]
    assert main(argv + [f"--token={t}" for t in tokens]) == 0
    back = read_vectors(out, "gt")
    assert back.attrs[VECTORS_ATTR]["sample_ids"] == tokens.tolist()
    assert "ground-truth element(s)" in capsys.readouterr().out
    assert main([*argv[:-1], str(tmp_path / "gt.csv"), f"--token={tokens[0]}"]) == 2
    assert "--vectors" in capsys.readouterr().err
    json.dumps(back.attrs[VECTORS_ATTR])  # the metadata is plain JSON
