"""nuScenes map expansion reader, on the synthetic boston-seaport fixture (real roads, synthetic map)."""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import shutil

import numpy as np
import pytest
import shapely
from conftest import AV2_LOG, NUSCENES_ROOT, one_line_message
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError, DatasetError, HDMapError
from sdprior.hdmap import load_hdmap, map_expansion_dir, map_expansion_path
from sdprior.hdmap.nuscenes import discretize_arcline

MAP_JSON = NUSCENES_ROOT / "maps" / "expansion" / "boston-seaport.json"


@pytest.fixture(scope="module")
def raw() -> dict:
    return json.loads(MAP_JSON.read_text())


@pytest.fixture(scope="module")
def hdmap():
    return load_hdmap(MAP_JSON)


def _raw_polygon(raw: dict, token: str) -> shapely.Polygon:
    nodes = {n["token"]: (n["x"], n["y"]) for n in raw["node"]}
    rec = next(p for p in raw["polygon"] if p["token"] == token)
    return shapely.Polygon(
        [nodes[t] for t in rec["exterior_node_tokens"]], [[nodes[t] for t in h["node_tokens"]] for h in rec["holes"]]
    )


def _write(tmp_path, data, name="boston-seaport.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_classes_and_arrays(hdmap, raw):
    assert tuple(hdmap.class_lines)[:3] == CLASSES
    assert hdmap.city == "boston-seaport" and hdmap.dataset == "nuscenes"
    for name in CLASSES:
        assert hdmap.class_lines[name], name
        for line in hdmap.class_lines[name]:
            assert line.dtype == np.float64 and line.ndim == 2 and line.shape[1] == 2 and len(line) >= 2
    # without a box every divider record becomes one polyline
    assert len(hdmap.class_lines["divider"]) == len(raw["road_divider"]) + len(raw["lane_divider"])
    # one centre line per lane that has arc-line paths, in driving direction (from_edge -> to_edge)
    assert len(hdmap.lane_centerlines) == len(raw["arcline_path_3"])
    # the bounds are the extent of all the geometry (class lines and lane centre lines)
    pts = np.concatenate([line for lines in [*hdmap.class_lines.values(), hdmap.lane_centerlines] for line in lines])
    assert hdmap.bounds == (*pts.min(axis=0).tolist(), *pts.max(axis=0).tolist())


def test_boundary_is_outline_of_road_segments_and_lanes(hdmap, raw):
    rings = hdmap.class_lines["boundary"]
    assert all(np.array_equal(r[0], r[-1]) for r in rings), "boundary rings are closed"
    polys = [shapely.make_valid(_raw_polygon(raw, rec["polygon_token"])) for rec in raw["road_segment"] + raw["lane"]]
    union = shapely.union_all(polys)
    assert hdmap.drivable_area.is_valid
    assert math.isclose(hdmap.drivable_area.area, union.area, rel_tol=1e-9)
    # every boundary vertex is on the union's outline, and the outline is fully covered by the rings
    outline = union.boundary
    assert shapely.distance(shapely.points(np.concatenate(rings)), outline).max() < 1e-6
    assert math.isclose(sum(shapely.length(shapely.linestrings(r)) for r in rings), outline.length, rel_tol=1e-9)


def test_polygon_holes_and_self_intersection_are_repaired(hdmap, raw):
    raw_polys = [_raw_polygon(raw, rec["polygon_token"]) for rec in raw["road_segment"] + raw["lane"]]
    invalid = [p for p in raw_polys if not p.is_valid]
    holed = [p for p in raw_polys if len(p.interiors)]
    assert invalid, "the fixture has a self-intersecting polygon"
    assert holed, "the fixture has polygons with holes"
    # each traffic island (a hole no lane covers) comes back as an interior ring of the boundary
    rings = [shapely.Polygon(r) for r in hdmap.class_lines["boundary"]]
    for poly in holed:
        island = shapely.Polygon(poly.interiors[0])
        assert any(
            r.equals_exact(island, 1e-3) or (abs(r.area - island.area) < 1e-3 and r.contains(island.centroid))
            for r in rings
        )
    # the repaired bow-tie lane still contributes its area (make_valid, no crash, no loss)
    bowtie = invalid[0]
    assert hdmap.drivable_area.buffer(1e-6).covers(shapely.make_valid(bowtie))


def test_ped_crossing_modes(raw):
    outline = load_hdmap(MAP_JSON, ped_crossing_mode="outline").class_lines["ped_crossing"]
    edges = load_hdmap(MAP_JSON, ped_crossing_mode="edges").class_lines["ped_crossing"]
    assert all(np.array_equal(r[0], r[-1]) for r in outline)
    crossings = [_raw_polygon(raw, rec["polygon_token"]) for rec in raw["ped_crossing"]]
    union = shapely.union_all(crossings)
    assert math.isclose(sum(shapely.Polygon(r).area for r in outline), union.area, rel_tol=1e-9)
    assert len(edges) == 2 * len(crossings)
    for poly, pair in zip(crossings, zip(edges[0::2], edges[1::2])):
        ring = np.asarray(poly.exterior.coords)
        lengths = np.sort(np.linalg.norm(np.diff(ring, axis=0), axis=1))
        got = sorted(float(np.linalg.norm(e[1] - e[0])) for e in pair)
        assert np.allclose(got, lengths[-2:]), "edges mode keeps the two longest edges"
    with pytest.raises(ConfigError, match="^ped_crossing_mode: unknown mode 'middle'"):
        load_hdmap(MAP_JSON, ped_crossing_mode="middle")


@pytest.mark.parametrize("kwargs", [{"include_unmarked": True}, {"dedupe_tol_m": 1.0}, {"boundary_tol_m": 1.0}])
def test_av2_options_are_refused_for_nuscenes(kwargs):
    with pytest.raises(ConfigError, match=f"^{next(iter(kwargs))}: Argoverse 2 map option"):
        load_hdmap(MAP_JSON, **kwargs)


def test_map_expansion_path(tmp_path):
    assert map_expansion_path(NUSCENES_ROOT, "boston-seaport") == MAP_JSON
    assert map_expansion_path(str(NUSCENES_ROOT), "boston-seaport") == MAP_JSON
    assert map_expansion_dir(NUSCENES_ROOT) == MAP_JSON.parent
    with pytest.raises(DatasetError, match="'singapore-onenorth' not found: .*maps there: boston-seaport") as info:
        map_expansion_path(NUSCENES_ROOT, "singapore-onenorth")
    one_line_message(info)
    with pytest.raises(DatasetError, match="does not exist: unpack the nuScenes map expansion") as info:
        map_expansion_path(tmp_path, "boston-seaport")
    one_line_message(info)


def test_box_restricts_and_matches_clipping(hdmap):
    # a 300 m x 200 m box around a pedestrian crossing, so that every class has lines in it
    cx, cy = hdmap.class_lines["ped_crossing"][-1].mean(axis=0)
    box = (cx - 150.0, cy - 100.0, cx + 150.0, cy + 100.0)
    part = load_hdmap(MAP_JSON, box=box)
    assert part.bounds == box
    for name in CLASSES:
        pts = np.concatenate(part.class_lines[name])
        assert (pts[:, 0] >= box[0] - 1e-9).all() and (pts[:, 0] <= box[2] + 1e-9).all()
        assert (pts[:, 1] >= box[1] - 1e-9).all() and (pts[:, 1] <= box[3] + 1e-9).all()
        # the geometry inside the box does not depend on whether the map was read for the box
        full = shapely.clip_by_rect(
            shapely.multilinestrings([shapely.linestrings(line) for line in hdmap.class_lines[name]]), *box
        )
        got = sum(shapely.length(shapely.linestrings(line)) for line in part.class_lines[name])
        assert math.isclose(got, full.length, rel_tol=1e-9), name


def test_fixture_poses_lie_on_the_synthetic_roads(hdmap):
    # the synthetic nuScenes tables drive D Street and Summer Street: their poses are on this map's roads
    import pandas as pd

    poses = pd.read_csv(NUSCENES_ROOT / "fixture_poses.csv")
    assert shapely.contains_xy(hdmap.drivable_area, poses["x"].to_numpy(), poses["y"].to_numpy()).all()


def test_fixture_is_reproducible():
    spec = importlib.util.spec_from_file_location("make_map_expansion", NUSCENES_ROOT / "make_map_expansion.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    blob = json.dumps(module.build(), sort_keys=True, separators=(",", ":")).encode("utf-8")
    assert blob == MAP_JSON.read_bytes()


@pytest.mark.parametrize("version", ["1.0", "1.2", None])
def test_old_or_missing_version_is_refused(tmp_path, raw, version):
    data = copy.copy(raw)
    if version is None:
        data.pop("version")
    else:
        data["version"] = version
    with pytest.raises(HDMapError, match="too old") as info:
        load_hdmap(_write(tmp_path, data))
    one_line_message(info)


@pytest.mark.parametrize("data", [{}, {"token": "abc", "scene_token": "def"}, {"version": "1.3", "meta": {}}])
def test_a_json_without_map_layers_is_not_an_hd_map(tmp_path, data):
    # e.g. a nuScenes table record or some other JSON: not "version 1.0 too old"
    with pytest.raises(HDMapError, match="boston-seaport.json: not an HD map") as info:
        load_hdmap(_write(tmp_path, data))
    one_line_message(info)


def test_unknown_version_string(tmp_path, raw):
    with pytest.raises(HDMapError, match="unknown map version"):
        load_hdmap(_write(tmp_path, {**raw, "version": "v2-beta"}))


def test_missing_layers_are_named(tmp_path, raw):
    data = {k: v for k, v in raw.items() if k not in ("lane", "polygon")}
    with pytest.raises(HDMapError, match="missing map layer.*polygon, lane"):
        load_hdmap(_write(tmp_path, data))


def test_unreadable_json(tmp_path):
    path = tmp_path / "boston-seaport.json"
    path.write_bytes(MAP_JSON.read_bytes()[:5000])
    with pytest.raises(HDMapError, match="not valid JSON"):
        load_hdmap(path)
    path.write_text("[1, 2]")
    with pytest.raises(HDMapError, match="not an HD map \\(expected a JSON object of map layers, got list\\)"):
        load_hdmap(path)
    with pytest.raises(HDMapError, match="not found"):
        load_hdmap(tmp_path / "nowhere.json")


def test_dangling_reference(tmp_path, raw):
    data = copy.deepcopy(raw)
    data["line"][0]["node_tokens"][0] = "no-such-node"
    with pytest.raises(HDMapError, match="unknown node 'no-such-node'"):
        load_hdmap(_write(tmp_path, data))


def test_unknown_keys_and_missing_arclines_are_fine(tmp_path, raw):
    data = {k: v for k, v in raw.items() if k != "arcline_path_3"}
    data["extra_layer"] = [{"token": "x"}]
    hd = load_hdmap(_write(tmp_path, data))
    assert hd.lane_centerlines == () and hd.lane_types == () and hd.class_lines["boundary"]


def test_quarter_circle_arcline():
    path = {"start_pose": [0.0, 0.0, 0.0], "shape": "LSL", "radius": 10.0, "segment_length": [math.pi * 5, 0.0, 0.0]}
    pts = discretize_arcline(path, 0.5)
    assert np.allclose(pts[0], [0, 0]) and np.allclose(pts[-1], [10, 10], atol=1e-9)
    assert np.allclose(np.hypot(pts[:, 0], pts[:, 1] - 10.0), 10.0)  # on the circle about (0, 10)
    right = discretize_arcline({**path, "shape": "RSR"}, 0.5)
    assert np.allclose(right[-1], [10, -10], atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-1e3, 1e3),
    y=st.floats(-1e3, 1e3),
    yaw=st.floats(-math.pi, math.pi),
    shape=st.sampled_from(["LSL", "LSR", "RSL", "RSR", "LRL", "RLR"]),
    radius=st.floats(5.0, 200.0),
    lengths=st.lists(st.floats(0.0, 30.0), min_size=3, max_size=3),
)
def test_arcline_spacing_and_length(x, y, yaw, shape, radius, lengths):
    path = {"start_pose": [x, y, yaw], "shape": shape, "radius": radius, "segment_length": lengths}
    pts = discretize_arcline(path, 0.5)
    assert np.allclose(pts[0], [x, y])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert (steps <= 0.5 + 1e-9).all()
    # chords of arcs no longer than 0.5 m on radius >= 5 m lose < 0.1 % of the length
    assert sum(lengths) * (1 - 1e-3) - 1e-9 <= steps.sum() <= sum(lengths) + 1e-9


def test_malformed_records_and_dataroot(tmp_path, raw):
    data = copy.deepcopy(raw)
    data["node"][3]["x"] = "east"
    with pytest.raises(HDMapError, match="malformed 'node' records"):
        load_hdmap(_write(tmp_path, data))
    data = copy.deepcopy(raw)
    data["lane"][0] = "not a record"
    with pytest.raises(HDMapError, match="malformed map record"):
        load_hdmap(_write(tmp_path, data))
    with pytest.raises(HDMapError, match="is a nuScenes dataroot: pass one map file .*boston-seaport.json"):
        load_hdmap(NUSCENES_ROOT)


def test_an_av2_archive_under_another_name_is_recognised(tmp_path):
    archive = next((AV2_LOG / "map").glob("log_map_archive_*.json"))
    renamed = tmp_path / "x.json"
    shutil.copy(archive, renamed)
    with pytest.raises(HDMapError, match="looks like an Argoverse 2 map archive"):
        load_hdmap(renamed)
