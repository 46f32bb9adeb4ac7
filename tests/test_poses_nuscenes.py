"""nuScenes pose reader on the synthetic fixture dataroot (real Boston roads), and on edited copies."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import shutil
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from conftest import BOSTON_SHP, NUSCENES_ROOT

from sdprior.errors import DatasetError, SdpriorError
from sdprior.poses import PoseSource
from sdprior.poses import nuscenes as nuscenes_module
from sdprior.poses.nuscenes import NuScenesPoses

VERSION = "v1.0-sdprior-fixture"
TABLES = NUSCENES_ROOT / VERSION


def load_generator():
    spec = importlib.util.spec_from_file_location("make_fixture", NUSCENES_ROOT / "make_fixture.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
    return module


def expected_poses() -> list[dict]:
    with open(NUSCENES_ROOT / "fixture_poses.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def table(name: str, root: Path = TABLES) -> list[dict]:
    return json.loads((root / f"{name}.json").read_text())


def write_table(root: Path, name: str, rows: list[dict]) -> None:
    (root / f"{name}.json").write_text(json.dumps(rows))


@pytest.fixture
def copy_root(tmp_path) -> Path:
    """A writable copy of the fixture dataroot (tables only)."""
    shutil.copytree(TABLES, tmp_path / VERSION)
    return tmp_path


def angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


# -- the fixture -------------------------------------------------------------------------------------


def test_fixture_poses_equal_the_generators():
    reader = NuScenesPoses(NUSCENES_ROOT)  # the only version is found
    assert reader.version == VERSION
    rows = expected_poses()
    assert len(reader) == len(rows) == 70
    poses, locations = reader.poses([r["sample_id"] for r in rows])
    want = np.array([[float(r["x"]), float(r["y"]), float(r["yaw_deg"])] for r in rows])
    np.testing.assert_allclose(poses[:, :2], want[:, :2], atol=1e-6)
    assert angle_diff(poses[:, 2], want[:, 2]).max() < 1e-6
    assert locations == ["boston-seaport"] * 70
    pose, location = reader.pose(rows[0]["sample_id"])
    assert pose.shape == (3,) and location == "boston-seaport"
    assert reader.location(rows[-1]["sample_id"]) == "boston-seaport"


def test_the_reader_is_a_pose_source_keyed_by_token():
    reader = NuScenesPoses(NUSCENES_ROOT, VERSION)
    assert isinstance(reader, PoseSource)
    ids = reader.sample_ids()
    assert ids == reader.sample_tokens() == reader.pose_set().sample_ids and len(ids) == len(reader) == 70
    chosen = [ids[5], ids[0]]
    np.testing.assert_array_equal(reader.poses_at(chosen), reader.poses(chosen)[0])
    np.testing.assert_array_equal(reader.pose_at(ids[3]), reader.pose(ids[3])[0])
    np.testing.assert_array_equal(reader.pose_set(chosen).poses, reader.poses_at(chosen))
    with pytest.raises(DatasetError, match="unknown sample token"):
        reader.poses_at(["nope"])


def test_decoy_rows_are_not_picked():
    """Each sample's CAM_FRONT key frame and non-key LIDAR_TOP sweep have other ego poses: never returned."""
    channel_of = {s["token"]: s["channel"] for s in table("sensor")}
    calib_channel = {c["token"]: channel_of[c["sensor_token"]] for c in table("calibrated_sensor")}
    ego = {e["token"]: np.array(e["translation"][:2]) for e in table("ego_pose")}
    reader = NuScenesPoses(NUSCENES_ROOT, VERSION)
    kinds = {"key": 0, "cam": 0, "sweep": 0}
    for row in table("sample_data"):
        pose, _ = reader.pose(row["sample_token"])
        distance = np.hypot(*(pose[:2] - ego[row["ego_pose_token"]]))
        is_key_lidar = row["is_key_frame"] and calib_channel[row["calibrated_sensor_token"]] == "LIDAR_TOP"
        if is_key_lidar:
            kinds["key"] += 1
            assert distance < 1e-6
        else:
            kinds["cam" if calib_channel[row["calibrated_sensor_token"]] == "CAM_FRONT" else "sweep"] += 1
            assert distance > 0.3
    assert kinds == {"key": 70, "cam": 70, "sweep": 68}


def test_sample_tokens_follow_the_scene_chains():
    reader = NuScenesPoses(NUSCENES_ROOT, VERSION)
    samples = {s["token"]: s for s in table("sample")}
    chained = []
    for scene in table("scene"):
        token = scene["first_sample_token"]
        scene_tokens = []
        while token:
            scene_tokens.append(token)
            token = samples[token]["next"]
        assert reader.sample_tokens(scene["name"]) == scene_tokens
        assert len(scene_tokens) == scene["nbr_samples"]
        chained += scene_tokens
    assert reader.sample_tokens() == chained == [r["sample_id"] for r in expected_poses()]
    assert reader.scene_names() == ["scene-sdprior-0001", "scene-sdprior-0002"]
    with pytest.raises(DatasetError, match="unknown scene 'scene-0061'"):
        reader.sample_tokens("scene-0061")


def test_fixture_drives_on_real_boston_roads():
    """Key poses lie on pmapnet-preset OSM centre lines and head along them (within 2 degrees)."""
    import geopandas as gpd
    import shapely

    from sdprior.cities import get_city
    from sdprior.osm.categories import PRESETS

    ways = gpd.read_file(BOSTON_SHP)
    ways = ways[ways["type"].isin(PRESETS["pmapnet"])].to_crs(get_city("boston-seaport").crs())
    lines = ways.geometry.values
    tree = shapely.STRtree(lines)
    poses = NuScenesPoses(NUSCENES_ROOT, VERSION).pose_set().poses
    points = shapely.points(poses[:, :2])
    point_idx, line_idx = tree.query(points, predicate="dwithin", distance=0.01)
    assert set(point_idx.tolist()) == set(range(len(poses)))  # every pose is on a road
    line = lines[line_idx]
    s = shapely.line_locate_point(line, points[point_idx])
    ahead = shapely.get_coordinates(shapely.line_interpolate_point(line, s + 0.5))
    # (a negative distance would count from the line's end)
    behind = shapely.get_coordinates(shapely.line_interpolate_point(line, np.maximum(s - 0.5, 0.0)))
    heading = np.degrees(np.arctan2(ahead[:, 1] - behind[:, 1], ahead[:, 0] - behind[:, 0]))
    error = angle_diff(heading, poses[point_idx, 2])
    best = np.full(len(poses), np.inf)
    np.minimum.at(best, point_idx, error)
    assert best.max() < 2.0  # heading along the way, in its digitised direction
    steps = np.hypot(*np.diff(poses[:40, :2], axis=0).T)
    np.testing.assert_allclose(steps, 5.0, atol=0.01)


def test_generator_reproduces_the_committed_fixture(tmp_path):
    generator = load_generator()
    generator.write(tmp_path)
    for path in sorted(TABLES.glob("*.json")):
        assert_close_json(
            json.loads((tmp_path / VERSION / path.name).read_text()), json.loads(path.read_text()), path.name
        )
    assert sorted(p.name for p in (tmp_path / VERSION).glob("*.json")) == sorted(p.name for p in TABLES.glob("*.json"))
    with open(tmp_path / "fixture_poses.csv", newline="") as fh:
        regenerated = list(csv.DictReader(fh))
    assert [r["sample_id"] for r in regenerated] == [r["sample_id"] for r in expected_poses()]
    assert sum(p.stat().st_size for p in TABLES.glob("*.json")) < 1_000_000
    for row in table("map"):  # the devkit's loader wants the map mask file to exist
        assert (tmp_path / row["filename"]).is_file() and (NUSCENES_ROOT / row["filename"]).is_file()


def assert_close_json(a, b, where: str) -> None:
    if isinstance(a, float) or isinstance(b, float):
        assert math.isclose(a, b, abs_tol=1e-6), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_close_json(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close_json(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


# -- errors ------------------------------------------------------------------------------------------


def test_missing_dataroot_and_version(tmp_path):
    with pytest.raises(DatasetError, match="dataroot not found"):
        NuScenesPoses(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no nuScenes tables under"):
        NuScenesPoses(tmp_path)
    with pytest.raises(DatasetError, match=r"version 'v1.0-mini' not found .*versions there: v1.0-sdprior-fixture"):
        NuScenesPoses(NUSCENES_ROOT, "v1.0-mini")


def test_several_versions_need_a_choice(copy_root):
    shutil.copytree(copy_root / VERSION, copy_root / "v1.0-other")
    with pytest.raises(DatasetError, match="several nuScenes versions .*v1.0-other, v1.0-sdprior-fixture"):
        NuScenesPoses(copy_root)
    assert len(NuScenesPoses(copy_root, "v1.0-other")) == 70


@pytest.mark.parametrize("name", ["ego_pose", "sample_data", "log"])
def test_missing_table_is_named(copy_root, name):
    (copy_root / VERSION / f"{name}.json").unlink()
    with pytest.raises(DatasetError, match=f"table {name}.json is missing") as info:
        NuScenesPoses(copy_root)
    assert "\n" not in str(info.value)


def test_unknown_token_says_how_many_and_suggests():
    reader = NuScenesPoses(NUSCENES_ROOT, VERSION)
    first = reader.sample_tokens()[0]
    with pytest.raises(DatasetError, match=f"not among the 70 samples.*did you mean {first}"):
        reader.pose(first[:10])
    typo = first[:-1] + ("0" if first[-1] != "0" else "1")
    with pytest.raises(DatasetError, match=f"closest token: {first}"):
        reader.poses([first, typo])
    with pytest.raises(DatasetError, match="not among the 70 samples") as info:
        reader.location("scene-0061")
    assert "did you mean" not in str(info.value)
    assert first in reader and "x" not in reader


def test_sample_without_lidar_key_frame(copy_root):
    rows = table("sample_data", copy_root / VERSION)
    victim = rows[0]["sample_token"]
    lidar_sensor = next(s["token"] for s in table("sensor") if s["channel"] == "LIDAR_TOP")
    lidar_calibs = {c["token"] for c in table("calibrated_sensor") if c["sensor_token"] == lidar_sensor}
    kept = [
        r
        for r in rows
        if not (r["sample_token"] == victim and r["is_key_frame"] and r["calibrated_sensor_token"] in lidar_calibs)
    ]
    assert len(kept) == len(rows) - 1
    write_table(copy_root / VERSION, "sample_data", kept)
    reader = NuScenesPoses(copy_root, cache=False)
    with pytest.raises(DatasetError, match=f"sample {victim} has no LIDAR_TOP key frame"):
        reader.pose(victim)
    assert len(reader) == 70  # the other samples still answer
    reader.pose(reader.sample_tokens()[1])


def test_missing_ego_pose_and_bad_json(copy_root):
    root = copy_root / VERSION
    key_ego = table("sample_data", root)[0]["ego_pose_token"]
    write_table(root, "ego_pose", [e for e in table("ego_pose", root) if e["token"] != key_ego])
    reader = NuScenesPoses(copy_root, cache=False)
    with pytest.raises(DatasetError, match="ego pose of sample .* is missing from ego_pose.json"):
        reader.pose(reader.sample_tokens()[0])
    (root / "ego_pose.json").write_text((root / "ego_pose.json").read_text()[:500])
    with pytest.raises(DatasetError, match="ego_pose.json is not valid JSON"):
        len(NuScenesPoses(copy_root, cache=False))
    rows = table("sample", root)
    del rows[3]["scene_token"]
    write_table(root, "sample", rows)
    with pytest.raises(SdpriorError, match="sample.json: row 3 lacks field.*scene_token"):
        len(NuScenesPoses(copy_root, cache=False))


# -- streaming and caching ---------------------------------------------------------------------------


def test_large_sample_data_is_streamed(copy_root):
    """50k extra decoy rows (camera key frames, lidar sweeps, with their own ego poses) change nothing."""
    root = copy_root / VERSION
    rows = table("sample_data", root)
    egos = table("ego_pose", root)
    calib = {c["sensor_token"]: c["token"] for c in table("calibrated_sensor")}
    sensors = {s["channel"]: s["token"] for s in table("sensor")}
    samples = [s["token"] for s in table("sample")]
    rng = np.random.default_rng(7)
    for i in range(50_000):
        is_cam = i % 2 == 0
        ego_token = f"decoy-ego-{i:06d}"
        rows.append(
            {
                "token": f"decoy-sd-{i:06d}",
                "sample_token": samples[i % len(samples)],
                "ego_pose_token": ego_token,
                "calibrated_sensor_token": calib[sensors["CAM_FRONT" if is_cam else "LIDAR_TOP"]],
                "timestamp": 1533150000000000 + i,
                "fileformat": "jpg" if is_cam else "pcd",
                "is_key_frame": is_cam,
                "height": 900 if is_cam else 0,
                "width": 1600 if is_cam else 0,
                "filename": f"sweeps/decoy/{i}.bin",
                "prev": "",
                "next": "",
            }
        )
        if i % 10 == 0:  # decoys need no ego pose of their own: the others dangle, harmlessly
            egos.append(
                {
                    "token": ego_token,
                    "timestamp": 1533150000000000 + i,
                    "rotation": [1.0, 0.0, 0.0, 0.0],
                    "translation": [*rng.uniform(0, 3000, 2).tolist(), 0.0],
                }
            )
    write_table(root, "sample_data", rows)
    write_table(root, "ego_pose", egos)
    size = (root / "sample_data.json").stat().st_size
    assert size > 10_000_000

    reader = NuScenesPoses(copy_root, cache=False)
    tracemalloc.start()
    start = time.perf_counter()
    count = len(reader)
    elapsed = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert count == 70
    assert peak < size / 4, f"peak {peak / 1e6:.1f} MB for a {size / 1e6:.1f} MB table: not streamed?"
    assert elapsed < 20
    want = expected_poses()
    poses, _ = reader.poses([r["sample_id"] for r in want])
    np.testing.assert_allclose(poses[:, :2], [[float(r["x"]), float(r["y"])] for r in want], atol=1e-6)


def test_index_is_cached_and_invalidated(copy_root, monkeypatch):
    first = NuScenesPoses(copy_root)
    tokens = first.sample_tokens()
    cached_files = list((Path(os.environ["SDPRIOR_DATA_DIR"]) / "cache" / "nuscenes-index").glob("*.npz"))
    assert cached_files

    def no_rebuild(*args, **kwargs):
        raise AssertionError("index rebuilt although cached")

    with monkeypatch.context() as patch:
        patch.setattr(nuscenes_module, "_build_index", no_rebuild)
        second = NuScenesPoses(copy_root)
        assert second.sample_tokens() == tokens
        np.testing.assert_array_equal(second.pose_set().poses, first.pose_set().poses)

    # editing a table changes its size/mtime: the next reader rebuilds and sees the edit
    root = copy_root / VERSION
    key_ego = table("sample_data", root)[0]["ego_pose_token"]
    egos = table("ego_pose", root)
    for e in egos:
        if e["token"] == key_ego:
            e["translation"] = [1.5, 2.5, 0.0]
    write_table(root, "ego_pose", egos)
    pose, _ = NuScenesPoses(copy_root).pose(tokens[0])
    np.testing.assert_allclose(pose[:2], [1.5, 2.5])
    # a damaged cache file is ignored
    for path in cached_files:
        path.write_bytes(b"garbage")
    assert NuScenesPoses(copy_root).sample_tokens() == tokens
