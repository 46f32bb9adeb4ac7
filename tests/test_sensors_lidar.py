"""LiDAR sweep readers: the nuScenes transform chain against known world points, the real AV2 sweep read
exactly, recipes equal to direct reads, and every bad input as one-line errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from sdprior.errors import ConfigError, DatasetError, InputFileError, SdpriorError
from sdprior.sensors import (
    LidarRecipe,
    NuScenesSensorTables,
    av2_recipe,
    nuscenes_recipe,
    read_av2_sweeps,
    read_nuscenes_sweeps,
    read_recipe,
)
from sdprior.sensors.se3 import se3_inverse

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
NUSC = FIXTURES / "nuscenes_lidar"
AV2_LOG = FIXTURES / "av2_sensor" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
AV2_SWEEP_NS = 315973157959879000
N_WORLD, BODY_INTENSITY = 120, 250.0


@pytest.fixture(scope="module")
def tables() -> NuScenesSensorTables:
    return NuScenesSensorTables(NUSC)


@pytest.fixture(scope="module")
def world() -> np.ndarray:
    return np.loadtxt(NUSC / "world_points.csv", delimiter=",", skiprows=1)[:, 1:]


def _one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message and message
    return message


# -- nuScenes: the chain ------------------------------------------------------------------------------


def test_every_sweep_lands_on_the_world_points(tables, world):
    """Each sweep's block, in the key frame's ego frame, is the known world points seen from that pose."""
    checked = 0
    for sample in tables.sample_tokens():
        ref = tables.key_frame(sample)
        chain = tables.previous(ref, 3)
        points = read_nuscenes_sweeps(NUSC, None, sample, sweeps=3)
        assert points.dtype == np.float32 and points.shape == (N_WORLD * len(chain), 5)
        ego_from_global = se3_inverse(ref.global_from_ego)
        expected = world @ ego_from_global[:3, :3].T + ego_from_global[:3, 3]
        for k, sd in enumerate(chain):  # current sweep first, then older ones
            block = points[k * N_WORLD : (k + 1) * N_WORLD]
            np.testing.assert_allclose(block[:, :3], expected, atol=1e-4)
            np.testing.assert_array_equal(block[:, 3], np.arange(N_WORLD, dtype=np.float32))
            assert np.all(block[:, 4] == np.float32((ref.timestamp - sd.timestamp) * 1e-6))
            checked += 1
    assert checked == 2 * 1 + 3 * 3  # first samples of the two scenes have one sweep, the others three


def test_dt_and_chain_walk_non_key_sweeps(tables):
    sample = tables.sample_tokens()[1]
    points = read_nuscenes_sweeps(NUSC, "v1.0-lidar-fixture", sample, sweeps=5)
    np.testing.assert_allclose(np.unique(points[:, 4]), [0.0, 0.05, 0.1, 0.15, 0.2], atol=1e-6)
    assert (points[:, 4] >= 0).all()
    # 10 sweeps back reach the scene's first key frame and stop there (11 sweeps exist before this sample)
    assert len(read_nuscenes_sweeps(NUSC, None, sample, sweeps=50)) == N_WORLD * 11


def test_min_distance_removes_the_ego_body_in_the_sensor_frame(tables):
    sample = tables.sample_tokens()[2]
    kept = read_nuscenes_sweeps(NUSC, None, sample, sweeps=2)
    assert not (kept[:, 3] == BODY_INTENSITY).any()
    everything = read_nuscenes_sweeps(NUSC, None, sample, sweeps=2, min_distance=0)
    assert (everything[:, 3] == BODY_INTENSITY).sum() == 2 * 8
    assert len(everything) == len(kept) + 16


def test_recipe_round_trip_equals_direct_read(tables):
    sample = tables.sample_tokens()[4]
    recipe = nuscenes_recipe(tables, sample, sweeps=3)
    assert recipe.format == "nuscenes" and recipe.sweeps == 3
    assert all(not Path(f).is_absolute() and f.endswith(".pcd.bin") for f in recipe.files)
    copy = LidarRecipe(recipe.files, recipe.transforms, recipe.dt, recipe.min_distance, recipe.format)
    assert copy == recipe
    np.testing.assert_array_equal(read_recipe(copy, NUSC), read_nuscenes_sweeps(NUSC, None, sample))


def test_camera_rows_are_not_sweeps(tables):
    ref = tables.key_frame(tables.sample_tokens()[1])
    assert ref.channel == "LIDAR_TOP" and ref.filename.startswith("samples/LIDAR_TOP/")
    assert all(sd.channel == "LIDAR_TOP" for sd in tables.previous(ref, 20))
    cams = NuScenesSensorTables(NUSC, channels=("CAM_FRONT",)).key_frame(tables.sample_tokens()[1])
    assert cams.filename.endswith(".jpg") and not np.array_equal(cams.ego_from_sensor, ref.ego_from_sensor)


# -- Argoverse 2: the real sweep ----------------------------------------------------------------------


def test_av2_sweep_read_exactly():
    import pyarrow.feather as feather

    table = feather.read_table(AV2_LOG / "sensors" / "lidar" / f"{AV2_SWEEP_NS}.feather")
    points = read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS, min_distance=0)
    assert points.dtype == np.float32 and points.shape == (table.num_rows, 5) == (100660, 5)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        np.testing.assert_array_equal(points[:, k], table.column(name).to_numpy().astype(np.float32))
    assert (points[:, 4] == 0).all()
    # the default filter drops nothing from this sweep: its closest point is 3.08 m from the ego origin
    np.testing.assert_array_equal(read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS), points)


def test_av2_recipe_round_trip_and_paths():
    recipe = av2_recipe(AV2_LOG, AV2_SWEEP_NS, sweeps=4)
    assert recipe.files == (f"sensors/lidar/{AV2_SWEEP_NS}.feather",)  # the log's only sweep: no older one
    np.testing.assert_array_equal(recipe.transforms[0], np.eye(4))
    np.testing.assert_array_equal(recipe.filter_from_file, np.eye(4))  # no calibration/ in this log
    under_root = av2_recipe(AV2_LOG, AV2_SWEEP_NS, root=AV2_LOG.parent.parent)
    assert under_root.files == (f"val/{AV2_LOG.name}/sensors/lidar/{AV2_SWEEP_NS}.feather",)
    np.testing.assert_array_equal(
        read_recipe(under_root, AV2_LOG.parent.parent), read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS)
    )


@pytest.fixture
def av2_two_sweeps(tmp_path) -> Path:
    """A copy of the log with a second, earlier sweep at the previous pose (the same points, re-stamped)."""
    import pyarrow.feather as feather

    log = tmp_path / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    stamps = feather.read_table(log / "city_SE3_egovehicle.feather").column("timestamp_ns").to_numpy()
    earlier = int(np.sort(stamps)[np.searchsorted(np.sort(stamps), AV2_SWEEP_NS) - 1])
    shutil.copy(log / "sensors" / "lidar" / f"{AV2_SWEEP_NS}.feather", log / "sensors" / "lidar" / f"{earlier}.feather")
    return log


def test_av2_earlier_sweep_is_chained_through_the_city_poses(av2_two_sweeps):
    from sdprior.sensors.lidar import av2_city_from_ego

    points = read_av2_sweeps(av2_two_sweeps, AV2_SWEEP_NS, sweeps=2, min_distance=0)
    recipe = av2_recipe(av2_two_sweeps, AV2_SWEEP_NS, sweeps=2)
    stamps, city_from_ego = av2_city_from_ego(av2_two_sweeps)
    i_ref, i_old = np.searchsorted(stamps, [AV2_SWEEP_NS, int(recipe.files[1].split("/")[-1].split(".")[0])])
    expected = se3_inverse(city_from_ego[i_ref]) @ city_from_ego[i_old]
    np.testing.assert_allclose(recipe.transforms[1], expected, atol=1e-12)
    n = len(points) // 2
    raw = points[:n, :3].astype(np.float64)
    np.testing.assert_allclose(points[n:, :3], raw @ expected[:3, :3].T + expected[:3, 3], atol=1e-3)
    assert points[n, 4] == np.float32((AV2_SWEEP_NS - (stamps[i_old])) * 1e-9) > 0


# -- bad input ----------------------------------------------------------------------------------------


def test_unknown_token(tables):
    with pytest.raises(DatasetError, match="unknown sample token 'nope'") as exc:
        read_nuscenes_sweeps(NUSC, None, "nope")
    _one_line(exc)


@pytest.mark.parametrize("sweeps", [0, -1, 1.5, True, "3"])
def test_bad_sweeps(sweeps):
    with pytest.raises(ConfigError, match="sweeps must be an integer >= 1"):
        read_nuscenes_sweeps(NUSC, None, "x", sweeps=sweeps)
    with pytest.raises(ConfigError, match="sweeps must be an integer >= 1"):
        read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS, sweeps=sweeps)


@pytest.mark.parametrize("distance", [-1.0, float("nan"), "far"])
def test_bad_min_distance(distance):
    with pytest.raises(ConfigError, match="min_distance"):
        read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS, min_distance=distance)


@pytest.fixture
def nusc_copy(tmp_path) -> Path:
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    return root


def test_missing_sweep_file(nusc_copy, tables):
    sample = tables.sample_tokens()[1]
    older = tables.previous(tables.key_frame(sample), 2)[1]
    (nusc_copy / older.filename).unlink()
    with pytest.raises(DatasetError, match="LiDAR sweep file not found: .*sweeps/LIDAR_TOP") as exc:
        read_nuscenes_sweeps(nusc_copy, None, sample)
    _one_line(exc)


def test_pcd_bin_size_not_a_multiple_of_20(nusc_copy, tables):
    sample = tables.sample_tokens()[0]
    path = nusc_copy / tables.key_frame(sample).filename
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(InputFileError, match=r"not a multiple of 20") as exc:
        read_nuscenes_sweeps(nusc_copy, None, sample)
    _one_line(exc)


def test_feather_without_the_columns(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as feather

    log = tmp_path / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    feather.write_feather(pa.table({"x": [1.0], "y": [2.0]}), log / "sensors" / "lidar" / f"{AV2_SWEEP_NS}.feather")
    with pytest.raises(InputFileError, match="lacks column.s. z, intensity") as exc:
        read_av2_sweeps(log, AV2_SWEEP_NS)
    _one_line(exc)
    (log / "sensors" / "lidar" / f"{AV2_SWEEP_NS}.feather").write_bytes(b"not feather")
    with pytest.raises(InputFileError, match="not a readable feather file"):
        read_av2_sweeps(log, AV2_SWEEP_NS)


def test_timestamp_with_no_sweep():
    with pytest.raises(DatasetError, match=f"no lidar sweep at timestamp {AV2_SWEEP_NS + 1}; nearest is") as exc:
        read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS + 1)
    _one_line(exc)


def test_log_without_sweeps_or_dir(tmp_path):
    with pytest.raises(DatasetError, match="log directory not found"):
        read_av2_sweeps(tmp_path / "nothing", AV2_SWEEP_NS)
    log = tmp_path / "log"
    log.mkdir()
    with pytest.raises(DatasetError, match="has no lidar sweep"):
        read_av2_sweeps(log, AV2_SWEEP_NS)


def test_recipe_refuses_inconsistent_parts():
    with pytest.raises(ConfigError, match="one transform and one dt per file"):
        LidarRecipe(("a", "b"), np.eye(4)[None], [0.0, 0.1], 2.2, "nuscenes")
    with pytest.raises(ConfigError, match="dt must be >= 0"):
        LidarRecipe(("a",), np.eye(4)[None], [-0.1], 2.2, "nuscenes")
    with pytest.raises(ConfigError, match="unknown LiDAR format"):
        LidarRecipe(("a",), np.eye(4)[None], [0.0], 2.2, "kitti")
    assert issubclass(ConfigError, SdpriorError)


def test_av2_min_distance_in_the_up_lidar_frame_with_calibration(tmp_path):
    """A log with calibration/egovehicle_SE3_sensor.feather is filtered in the up_lidar frame."""
    import pyarrow as pa
    import pyarrow.feather as feather

    from sdprior.sensors.se3 import se3_from_quaternion

    log = tmp_path / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    (log / "calibration").mkdir()
    yaw = np.radians(30.0)
    q_up = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    rows = {"sensor_name": ["ring_front_center", "up_lidar"], "qw": [1.0, q_up[0]], "qx": [0.0, 0.0],
            "qy": [0.0, 0.0], "qz": [0.0, q_up[3]], "tx_m": [1.6, 1.35], "ty_m": [0.0, 0.0], "tz_m": [1.4, 1.64]}  # fmt: skip
    feather.write_feather(pa.table(rows), log / "calibration" / "egovehicle_SE3_sensor.feather")
    recipe = av2_recipe(log, AV2_SWEEP_NS, min_distance=8.0)
    np.testing.assert_allclose(recipe.filter_from_file, se3_inverse(se3_from_quaternion(q_up, [1.35, 0, 1.64])))
    everything = read_av2_sweeps(log, AV2_SWEEP_NS, min_distance=0)
    local = (everything[:, :3].astype(np.float64) - [1.35, 0, 1.64]) @ se3_from_quaternion(q_up, [0, 0, 0])[:3, :3]
    far = ~((np.abs(local[:, 0]) < 8.0) & (np.abs(local[:, 1]) < 8.0))
    assert 0 < (~far).sum() < len(far)
    np.testing.assert_array_equal(read_av2_sweeps(log, AV2_SWEEP_NS, min_distance=8.0), everything[far])


@pytest.mark.parametrize(("rotation", "fragment"), [([0, 0, 0, 0], "zero rotation"), ([1, 0, 0], "needs translation")])
def test_bad_ego_pose_row(nusc_copy, rotation, fragment):
    import json

    path = nusc_copy / "v1.0-lidar-fixture" / "ego_pose.json"
    rows = json.loads(path.read_text())
    rows[3]["rotation"] = rotation
    path.write_text(json.dumps(rows))
    with pytest.raises(DatasetError, match=f"ego_pose.json: row {rows[3]['token']} .*{fragment}") as exc:
        NuScenesSensorTables(nusc_copy).sample_tokens()
    _one_line(exc)


def test_index_cache_gives_the_same_rows(tmp_path, monkeypatch):
    """The second reader loads the cached index; it holds the same rows, transforms included; a table
    that changes is read again."""
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path / "data"))
    fresh = NuScenesSensorTables(NUSC, cache=False)
    first = NuScenesSensorTables(NUSC)
    sample = first.sample_tokens()[3]
    first.key_frame(sample)  # reads the tables and writes the cache
    cached = list((tmp_path / "data" / "cache" / "nuscenes-sensors").glob("*.npz"))
    assert len(cached) == 1
    again = NuScenesSensorTables(NUSC)
    for a, b in zip(
        again.previous(again.key_frame(sample), 3), fresh.previous(fresh.key_frame(sample), 3), strict=True
    ):
        assert (a.token, a.filename, a.timestamp, a.prev, a.is_key_frame) == (
            b.token,
            b.filename,
            b.timestamp,
            b.prev,
            b.is_key_frame,
        )
        np.testing.assert_array_equal(a.global_from_ego, b.global_from_ego)
        np.testing.assert_array_equal(a.ego_from_sensor, b.ego_from_sensor)
    cached[0].write_bytes(b"damaged")  # a damaged cache is rebuilt, never an error
    assert NuScenesSensorTables(NUSC).sample_tokens() == fresh.sample_tokens()
