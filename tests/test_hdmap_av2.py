"""Argoverse 2 log-map reader, on the real Pittsburgh log of the fixtures."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil
import weakref

import numpy as np
import pytest
import shapely
from conftest import AV2_LOG, one_line_message

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError, HDMapError
from sdprior.hdmap import HDMap, find_archive, load_hdmap, parse_archive_name, read_av2_map
from sdprior.hdmap.av2 import lane_centerline

ARCHIVE = next((AV2_LOG / "map").glob("log_map_archive_*.json"))


@pytest.fixture(scope="module")
def raw() -> dict:
    return json.loads(ARCHIVE.read_text())


@pytest.fixture(scope="module")
def hdmap():
    return load_hdmap(AV2_LOG)


def _xy(points):
    return np.array([[p["x"], p["y"]] for p in points])


def _samples(line, step=1.0):
    geom = shapely.linestrings(line)
    return shapely.line_interpolate_point(geom, np.linspace(0, geom.length, max(int(geom.length / step) + 2, 2)))


def test_sources_and_city(hdmap):
    assert hdmap.city == "PIT" and hdmap.dataset == "av2" and hdmap.source == ARCHIVE
    for src in (AV2_LOG / "map", ARCHIVE):
        other = load_hdmap(src)
        for name in CLASSES:
            assert len(other.class_lines[name]) == len(hdmap.class_lines[name])
            assert all(np.array_equal(a, b) for a, b in zip(other.class_lines[name], hdmap.class_lines[name]))


def test_lane_centerlines(hdmap, raw):
    lanes = list(raw["lane_segments"].values())
    assert len(hdmap.lane_centerlines) == len(lanes)
    assert sorted(set(hdmap.lane_types)) == sorted({lane["lane_type"] for lane in lanes})
    for lane, centre in zip(lanes, hdmap.lane_centerlines):
        left, right = _xy(lane["left_lane_boundary"]), _xy(lane["right_lane_boundary"])
        # ends are the midpoints of the boundaries' ends; the line runs in driving direction
        assert np.allclose(centre[0], (left[0] + right[0]) / 2) and np.allclose(centre[-1], (left[-1] + right[-1]) / 2)
        # as many points as the denser boundary, and at least one per metre: steps of at most 1 m
        length = max(shapely.length(shapely.linestrings(left)), shapely.length(shapely.linestrings(right)))
        assert len(centre) == max(len(left), len(right), math.ceil(length) + 1)
        steps = np.linalg.norm(np.diff(centre, axis=0), axis=1)
        assert steps.max() <= 1.0 + 1e-6
        # never outside the lane
        lane_poly = shapely.make_valid(shapely.Polygon(np.vstack([left, right[::-1]])))
        assert shapely.distance(lane_poly, shapely.points(centre)).max() < 1e-6


def test_centerline_of_parallel_boundaries():
    left = np.array([[0.0, 2.0], [10.0, 2.0]])
    right = np.array([[0.0, -2.0], [4.0, -2.0], [10.0, -2.0]])
    centre = lane_centerline(left, right)
    assert np.allclose(centre[:, 1], 0.0) and np.allclose(centre[[0, -1], 0], [0.0, 10.0])
    assert np.allclose(np.diff(centre[:, 0]), 1.0)  # one point per metre


def test_boundary_is_outline_of_drivable_areas(hdmap, raw):
    areas = [shapely.Polygon(_xy(a["area_boundary"])) for a in raw["drivable_areas"].values()]
    union = shapely.union_all(shapely.make_valid(np.array(areas)))
    rings = hdmap.class_lines["boundary"]
    assert all(np.array_equal(r[0], r[-1]) for r in rings)
    assert math.isclose(sum(shapely.length(shapely.linestrings(r)) for r in rings), union.boundary.length, rel_tol=1e-9)
    # even-odd fill of the rings (exteriors and holes) gives back the union
    rebuilt = functools.reduce(shapely.symmetric_difference, [shapely.Polygon(r) for r in rings])
    assert math.isclose(shapely.symmetric_difference(rebuilt, union).area, 0.0, abs_tol=1e-6)


def test_ped_crossings(raw):
    crossings = list(raw["pedestrian_crossings"].values())
    outline = load_hdmap(AV2_LOG).class_lines["ped_crossing"]
    edges = load_hdmap(AV2_LOG, ped_crossing_mode="edges").class_lines["ped_crossing"]
    assert len(outline) == len(crossings) and len(edges) == 2 * len(crossings)
    for ring, rec in zip(outline, crossings):
        e1, e2 = _xy(rec["edge1"]), _xy(rec["edge2"])
        polygon = np.vstack([e1, e2[::-1], e1[:1]])  # the devkit's polygon, closed
        assert np.array_equal(ring[0], ring[-1])
        assert np.allclose(ring, polygon) or np.allclose(ring, polygon[::-1])  # turned counter-clockwise


def test_dividers_are_marked_unique_and_off_the_outline(hdmap, raw):
    dividers = hdmap.class_lines["divider"]
    assert dividers and len(hdmap.divider_types) == len(dividers)
    assert "NONE" not in hdmap.divider_types
    outline = shapely.multilinestrings([shapely.linestrings(r) for r in hdmap.class_lines["boundary"]])
    geoms = [shapely.linestrings(d) for d in dividers]
    for i, line in enumerate(dividers):
        pts = _samples(line)
        # not on the drivable-area outline
        assert np.mean(shapely.dwithin(pts, outline, 0.3)) < 0.5
        # not a duplicate of another kept divider
        others = shapely.multilinestrings(geoms[:i] + geoms[i + 1 :])
        assert np.mean(shapely.dwithin(pts, others, 0.3)) < 0.9
    # complete: every painted boundary is kept, covered by kept dividers, or on the outline
    kept = shapely.multilinestrings(geoms)
    for lane in raw["lane_segments"].values():
        for side in ("left", "right"):
            if lane[f"{side}_lane_mark_type"] == "NONE":
                continue
            pts = _samples(_xy(lane[f"{side}_lane_boundary"]))
            near = shapely.dwithin(pts, kept, 0.3) | shapely.dwithin(pts, outline, 0.3)
            assert np.mean(near) >= 0.5


def test_shared_boundaries_are_deduplicated(raw, hdmap):
    # neighbouring lanes list the same boundary twice: far fewer dividers than painted boundaries
    painted = sum(
        lane[f"{side}_lane_mark_type"] != "NONE" for lane in raw["lane_segments"].values() for side in ("left", "right")
    )
    assert len(hdmap.class_lines["divider"]) < 0.8 * painted


def test_include_unmarked(hdmap):
    every = load_hdmap(AV2_LOG, include_unmarked=True)
    assert len(every.class_lines["divider"]) > len(hdmap.class_lines["divider"])
    assert "NONE" in every.divider_types


def test_box(hdmap):
    cx, cy = np.mean(hdmap.bounds[0::2]), np.mean(hdmap.bounds[1::2])
    box = (cx - 60, cy - 60, cx + 60, cy + 60)
    part = load_hdmap(AV2_LOG, box=box)
    assert part.bounds == box
    for lines in [*part.class_lines.values(), part.lane_centerlines]:
        for line in lines:
            assert (line >= np.array(box[:2]) - 1e-9).all() and (line <= np.array(box[2:]) + 1e-9).all()
    assert len(part.lane_types) == len(part.lane_centerlines)
    assert len(part.lane_centerlines) > 0


def test_archive_names_and_cities():
    assert parse_archive_name(ARCHIVE.name) == ("adcf7d18-0510-35b0-a2fa-b4cea13a6d76", "PIT")
    assert parse_archive_name("log_map_archive_a____pit_city_1.json") == ("a", "PIT")  # the registry's spelling
    assert parse_archive_name(AV2_LOG / "map" / "log_map_archive_x____WDC_city_3.json") == ("x", "WDC")
    with pytest.raises(HDMapError, match="unknown city code 'XYZ'.*ATX, DTW, MIA, PAO, PIT, WDC") as info:
        parse_archive_name("log_map_archive_a____XYZ_city_1.json")
    one_line_message(info)
    with pytest.raises(HDMapError, match="unknown city code 'boston'"):  # a registry city, but not of AV2
        parse_archive_name("log_map_archive_a____boston_city_1.json")
    for bad in ("log_map_archive_a.json", "log_map_archive_a____PIT_city_x.json", "map.json"):
        with pytest.raises(HDMapError, match="not an Argoverse 2 map archive name"):
            parse_archive_name(bad)
    for src in (AV2_LOG, AV2_LOG / "map", ARCHIVE):
        assert find_archive(src) == (ARCHIVE, "PIT")


def test_missing_archive(tmp_path):
    (tmp_path / "map").mkdir()
    with pytest.raises(HDMapError, match="no map archive map/log_map_archive_<log>____<CITY>_city_<n>.json"):
        load_hdmap(tmp_path)
    for i in range(2):
        shutil.copy(ARCHIVE, tmp_path / "map" / f"log_map_archive_{i}____PIT_city_1.json")
    with pytest.raises(HDMapError, match="several map archives \\(2: ") as info:
        load_hdmap(tmp_path)
    one_line_message(info)
    with pytest.raises(HDMapError, match="HD map not found"):
        find_archive(tmp_path / "nowhere")


def test_unknown_city_in_the_archive_name(tmp_path):
    renamed = tmp_path / "log_map_archive_x____XYZ_city_1.json"
    shutil.copy(ARCHIVE, renamed)
    with pytest.raises(HDMapError, match="unknown city code 'XYZ'"):
        load_hdmap(renamed)


def test_missing_layers_and_bad_json(tmp_path, raw):
    path = tmp_path / "log_map_archive_x____PIT_city_1.json"
    path.write_text(json.dumps({"lane_segments": raw["lane_segments"]}))
    with pytest.raises(HDMapError, match="missing map layer.*pedestrian_crossings, drivable_areas"):
        load_hdmap(path)
    path.write_text("{not json")
    with pytest.raises(HDMapError, match="not valid JSON") as info:
        load_hdmap(path)
    one_line_message(info)
    bad = {**raw, "drivable_areas": {"1": {"id": 1}}}
    path.write_text(json.dumps(bad))
    with pytest.raises(HDMapError, match="malformed map record \\(KeyError: 'area_boundary'\\)") as info:
        load_hdmap(path)
    one_line_message(info)


def test_a_json_without_map_layers_is_not_an_hd_map(tmp_path):
    path = tmp_path / "log_map_archive_x____PIT_city_1.json"
    path.write_text(json.dumps({"version": "1.0", "token": "abc"}))
    with pytest.raises(HDMapError, match="not an HD map"):
        load_hdmap(path)
    path.write_text("[]")
    with pytest.raises(HDMapError, match="not an HD map"):
        load_hdmap(path)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"ped_crossing_mode": "middle"}, "ped_crossing_mode"),
        ({"dedupe_tol_m": -1.0}, "dedupe_tol_m"),
        ({"boundary_tol_m": float("nan")}, "boundary_tol_m"),
    ],
)
def test_bad_options_name_the_parameter(kwargs, name):
    with pytest.raises(ConfigError, match=rf"^{name}\b") as info:
        read_av2_map(AV2_LOG, **kwargs)
    one_line_message(info)


def test_self_intersecting_drivable_area_is_repaired(tmp_path, raw):
    bowtie = [{"x": x, "y": y, "z": 0.0} for x, y in [(0, 0), (10, 10), (10, 0), (0, 10)]]
    data = {**raw, "drivable_areas": {**raw["drivable_areas"], "99": {"id": 99, "area_boundary": bowtie}}}
    path = tmp_path / "log_map_archive_x____PIT_city_1.json"
    path.write_text(json.dumps(data))
    hd = load_hdmap(path)
    assert hd.drivable_area.is_valid
    assert hd.drivable_area.covers(shapely.Point(1, 5)) and hd.drivable_area.covers(shapely.Point(9, 5))
    assert hd.city == "PIT"


def test_ring_orientation(hdmap):
    # HDMapNet's convention: boundary exteriors clockwise, holes counter-clockwise; crossings counter-clockwise
    def signed_area(r):
        return 0.5 * float(np.dot(r[:-1, 0], r[1:, 1]) - np.dot(r[1:, 0], r[:-1, 1]))

    rings = hdmap.class_lines["boundary"]
    areas = np.array([signed_area(r) for r in rings])
    outer = np.argmax(np.abs(areas))
    assert areas[outer] < 0 and (np.delete(areas, outer) > 0).all()  # one exterior, the rest are holes
    assert all(signed_area(r) > 0 for r in hdmap.class_lines["ped_crossing"])


def test_a_map_is_a_frozen_value(hdmap):
    with pytest.raises(dataclasses.FrozenInstanceError):
        hdmap.bounds = (0.0, 0.0, 1.0, 1.0)
    assert all(isinstance(lines, tuple) for lines in hdmap.class_lines.values())
    assert isinstance(hdmap.lane_centerlines, tuple) and isinstance(hdmap.lane_types, tuple)
    # hashed and compared by identity: a cache key that goes away with the map
    twin = dataclasses.replace(hdmap)
    assert twin != hdmap and hash(twin) != hash(hdmap) and twin.class_lines == hdmap.class_lines
    cache = weakref.WeakKeyDictionary({twin: "index"})
    assert cache[twin] == "index"
    del twin
    assert len(cache) == 0


def test_map_construction():
    lane = np.array([[0.0, 0.0], [10.0, 0.0]])
    hd = HDMap({"boundary": [lane], "stop_line": [lane]}, [lane], [0, 0, 10, 1], source="x.json")
    assert tuple(hd.class_lines) == (*CLASSES, "stop_line") and hd.class_lines["divider"] == ()
    assert hd.lane_types == (None,) and hd.bounds == (0.0, 0.0, 10.0, 1.0) and str(hd.source) == "x.json"
    with pytest.raises(ConfigError, match="^lane_types: 2 lane types for 1 lane centre lines"):
        HDMap({}, [lane], (0, 0, 1, 1), lane_types=["CAR", "BUS"])
    with pytest.raises(ConfigError, match="^divider_types"):
        HDMap({"divider": [lane]}, [], (0, 0, 1, 1), divider_types=["SOLID", "DASHED"])
    with pytest.raises(ConfigError, match="^bounds"):
        HDMap({}, [], (0, 0, 1))
