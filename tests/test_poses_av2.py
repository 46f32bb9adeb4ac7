"""Argoverse 2 pose reader on the real Pittsburgh log, and on broken copies of it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.feather as feather
import pytest
from conftest import AV2_LOG

from sdprior.errors import DatasetError
from sdprior.poses import PoseSource
from sdprior.poses.av2 import AV2Log, find_av2_log_dirs, iter_av2_logs

LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion products a * b, [w, x, y, z], row-wise."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


@pytest.fixture(scope="module")
def log() -> AV2Log:
    return AV2Log(AV2_LOG)


@pytest.fixture(scope="module")
def raw():
    return feather.read_table(AV2_LOG / "city_SE3_egovehicle.feather").to_pandas()


def test_log_identity(log):
    assert log.log_id == LOG_ID
    assert log.city == "PIT"
    assert log.map_archive.name == f"log_map_archive_{LOG_ID}____PIT_city_57819.json"
    assert len(log) == 2637
    assert log.poses.shape == (2637, 3) and log.poses.dtype == np.float64


def test_timestamps_sorted_unique_int64(log, raw):
    assert log.timestamps.dtype == np.int64
    assert np.all(np.diff(log.timestamps) > 0)
    assert set(log.timestamps.tolist()) == set(raw["timestamp_ns"].tolist())


def test_positions_and_yaw_against_an_independent_rotation(log, raw):
    """Yaw = heading of the ego x axis rotated by q (q v q*), positions = tx_m, ty_m."""
    rows = raw.set_index("timestamp_ns").loc[log.timestamps]
    np.testing.assert_array_equal(log.poses[:, 0], rows["tx_m"].to_numpy())
    np.testing.assert_array_equal(log.poses[:, 1], rows["ty_m"].to_numpy())
    q = rows[["qw", "qx", "qy", "qz"]].to_numpy()
    conj = q * [1, -1, -1, -1]
    x_axis = np.tile([0.0, 1.0, 0.0, 0.0], (len(q), 1))
    rotated = hamilton(hamilton(q, x_axis), conj)[:, 1:]
    heading = np.degrees(np.arctan2(rotated[:, 1], rotated[:, 0]))
    assert angle_diff(log.poses[:, 2], heading).max() < 1e-9


def test_yaw_agrees_with_the_direction_of_travel(log):
    """Physical check: where the car moves more than 1 m, it moves along its yaw (forward driving)."""
    step = 200  # poses come at ~165 Hz: about 1.2 s apart
    d = log.poses[step:, :2] - log.poses[:-step, :2]
    moving = np.hypot(d[:, 0], d[:, 1]) > 1.0
    assert moving.sum() > 100
    travel = np.degrees(np.arctan2(d[moving, 1], d[moving, 0]))
    start_yaw = log.poses[:-step][moving, 2]
    assert np.median(angle_diff(travel, start_yaw)) < 1.0
    assert angle_diff(travel, start_yaw).max() < 3.0


def test_poses_lie_in_the_logs_map(log):
    """The poses and the log's HD map (city frame) cover the same area."""
    archive = json.loads(log.map_archive.read_text())
    points = np.array(
        [
            [p["x"], p["y"]]
            for lane in archive["lane_segments"].values()
            for side in ("left_lane_boundary", "right_lane_boundary")
            for p in lane[side]
        ]
    )
    low, high = points.min(axis=0), points.max(axis=0)
    assert np.all(log.poses[:, :2] > low) and np.all(log.poses[:, :2] < high)


def test_pose_at_exact_and_with_tolerance(log):
    t = int(log.timestamps[100])
    np.testing.assert_array_equal(log.pose_at(t), log.poses[100])
    np.testing.assert_array_equal(log.poses_at(log.timestamps[[5, 2, 7]]), log.poses[[5, 2, 7]])
    with pytest.raises(DatasetError, match=rf"no pose at timestamp {t + 3}; nearest is {t} \(-3 ns;"):
        log.pose_at(t + 3)
    np.testing.assert_array_equal(log.pose_at(t + 3, tolerance_ns=10), log.poses[100])
    before = int(log.timestamps[0]) - 10**9
    with pytest.raises(DatasetError, match=rf"nearest is {log.timestamps[0]} \(\+1.000 s; 2637 poses"):
        log.pose_at(before, tolerance_ns=1000)
    with pytest.raises(DatasetError, match="2 of 3 timestamps have no pose"):
        log.poses_at([t, t + 1, t + 2])
    with pytest.raises(DatasetError, match="must be integers"):
        log.poses_at([1.5])


def test_pose_set(log):
    everything = log.pose_set()
    assert len(everything) == 2637 and everything.unique_cities() == ["PIT"]
    chosen = log.pose_set([log.timestamps[3], log.timestamps[1]])
    assert chosen.sample_ids == [f"{LOG_ID}_{log.timestamps[3]}", f"{LOG_ID}_{log.timestamps[1]}"]
    np.testing.assert_array_equal(chosen.poses, log.poses[[3, 1]])


def test_the_log_is_a_pose_source_keyed_by_timestamp(log):
    assert isinstance(log, PoseSource)
    ids = log.sample_ids()
    assert len(ids) == len(log) == 2637 and ids[7] == f"{LOG_ID}_{log.timestamps[7]}"
    assert log.pose_set().sample_ids == ids
    np.testing.assert_array_equal(log.poses_at(log.timestamps[[4, 0]]), log.poses[[4, 0]])


def test_sweep_timestamps_fall_back_to_every_pose(log):
    assert not (AV2_LOG / "sensors" / "lidar").exists()  # the fixture has no sweeps
    np.testing.assert_array_equal(log.sweep_timestamps(), log.timestamps)


def test_sweep_timestamps_are_the_lidar_file_names(log_copy):
    lidar = log_copy / "sensors" / "lidar"
    lidar.mkdir(parents=True)
    ts = AV2Log(log_copy).timestamps
    sweeps = [int(ts[900]) + 7, int(ts[10]), int(ts[500]) - 3]
    for t in sweeps:
        (lidar / f"{t}.feather").write_bytes(b"")
    (lidar / "notes.feather").write_bytes(b"")  # not a timestamp: ignored
    (lidar / f"{int(ts[20])}.txt").write_text("x")  # not a sweep file: ignored
    got = AV2Log(log_copy).sweep_timestamps()
    assert got.dtype == np.int64 and got.tolist() == sorted(sweeps)
    log = AV2Log(log_copy)
    samples = log.pose_set(got, tolerance_ns=50_000_000)  # sweeps are matched to the nearest pose
    np.testing.assert_array_equal(samples.poses, log.poses[[10, 500, 900]])


def test_finding_logs_under_a_root():
    fixtures_av2 = AV2_LOG.parents[1]
    assert find_av2_log_dirs(fixtures_av2) == [AV2_LOG]  # <root>/<split>/<log>
    assert find_av2_log_dirs(AV2_LOG.parent) == [AV2_LOG]  # <root>/<log>
    assert find_av2_log_dirs(AV2_LOG) == [AV2_LOG]  # the log itself
    assert [lg.city for lg in iter_av2_logs(fixtures_av2)] == ["PIT"]


@pytest.fixture
def log_copy(tmp_path):
    target = tmp_path / "val" / LOG_ID
    shutil.copytree(AV2_LOG, target)
    return target


def test_errors(tmp_path, log_copy):
    with pytest.raises(DatasetError, match="log directory not found"):
        AV2Log(tmp_path / "missing")
    with pytest.raises(DatasetError, match="no Argoverse 2 log under"):
        find_av2_log_dirs(tmp_path / "val" / LOG_ID / "map")
    with pytest.raises(DatasetError, match="dataset root not found"):
        iter_av2_logs(tmp_path / "missing")
    archive = next((log_copy / "map").glob("log_map_archive_*.json"))
    shutil.copy(archive, archive.with_name(f"log_map_archive_{LOG_ID}____PIT_city_1.json"))
    with pytest.raises(DatasetError, match=f"^log {LOG_ID}: .*several map archives") as info:
        AV2Log(log_copy)
    assert "\n" not in str(info.value)
    for extra in (log_copy / "map").glob("log_map_archive_*.json"):
        extra.unlink()
    with pytest.raises(DatasetError, match=f"^log {LOG_ID}: .*no map archive"):
        AV2Log(log_copy)
    shutil.copy(AV2_LOG / "map" / archive.name, log_copy / "map" / archive.name.replace("PIT", "XYZ"))
    with pytest.raises(DatasetError, match="unknown city code 'XYZ'"):
        AV2Log(log_copy)
    (log_copy / "map" / archive.name.replace("PIT", "XYZ")).rename(
        log_copy / "map" / archive.name.replace("PIT", "pit")
    )
    assert AV2Log(log_copy).city == "PIT"  # the registry spells the code
    (log_copy / "city_SE3_egovehicle.feather").unlink()
    with pytest.raises(
        DatasetError, match="is not an Argoverse 2 log directory: it has no city_SE3_egovehicle.feather"
    ):
        AV2Log(log_copy)


def test_broken_feather(log_copy):
    path = log_copy / "city_SE3_egovehicle.feather"
    table = feather.read_table(path).drop_columns(["qz"])
    feather.write_feather(table, path)
    with pytest.raises(DatasetError, match="lacks column.*qz"):
        len(AV2Log(log_copy))
    path.write_bytes(b"not a feather file")
    with pytest.raises(DatasetError, match="not a readable feather file"):
        _ = AV2Log(log_copy).poses
