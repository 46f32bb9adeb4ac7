"""`sdprior ipm` and `sdprior cache --cameras` on the RENDERED camera fixtures: outputs, CacheDataset cameras,
verify, and every bad input as one line with nothing written."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import BOSTON_MAP, FIXTURES, assert_one_line_error, run_cli

from sdprior import CacheDataset
from sdprior.grid import EgoGrid
from sdprior.sensors.cameras import av2_cameras, nuscenes_cameras
from sdprior.sensors.ground_projection import ipm
from sdprior.sensors.images import read_images

NUSC = FIXTURES / "nuscenes_cameras"
AV2_ROOT = FIXTURES / "av2_cameras"
AV2_LOG = AV2_ROOT / "val" / "sdprior-rendered-av2-0001"
AV2_SWEEP_NS = 315970000000000000
SMALL = ("--range", "30x15", "--res", "0.25")
TOKENS = [row["token"] for row in json.loads((NUSC / "v1.0-cameras-fixture" / "sample.json").read_text())]


def test_ipm_nuscenes_writes_the_projection_and_a_picture(capsys, tmp_path, boston_store):
    out, png = tmp_path / "bev.npy", tmp_path / "bev.png"
    code, stdout, err = run_cli(
        capsys, "ipm", "--dataroot", NUSC, "--token", TOKENS[0], "--out", out, "--png", png,
        "--hdmap", BOSTON_MAP, "--sdmap", boston_store, *SMALL,
    )  # fmt: skip
    assert code == 0, err
    bev = np.load(out)
    frames = nuscenes_cameras(NUSC, None, TOKENS[0])
    assert bev.dtype == np.uint8 and bev.shape == (3, 60, 120)
    assert np.array_equal(bev, ipm(frames, read_images(frames), EgoGrid(30.0, 15.0, 0.25)))
    assert "6 camera(s)" in stdout and "HD map boston-seaport.json" in stdout and "SD boston-seaport" in stdout
    import cv2

    picture = cv2.imread(str(png))
    assert picture is not None and picture.shape[1] >= 720


def test_ipm_av2_with_some_cameras(capsys, tmp_path):
    out = tmp_path / "bev.npy"
    code, stdout, err = run_cli(
        capsys, "ipm", "--av2-log", AV2_LOG, "--timestamp", str(AV2_SWEEP_NS), "--cameras",
        "ring_front_center,ring_rear_left", "--out", out, "--png", tmp_path / "p.png", "--no-sd", *SMALL,
    )  # fmt: skip
    assert code == 0, err
    frames = av2_cameras(AV2_LOG, AV2_SWEEP_NS, ["ring_front_center", "ring_rear_left"])
    assert np.array_equal(np.load(out), ipm(frames, read_images(frames), EgoGrid(30.0, 15.0, 0.25)))
    assert "2 camera(s) (ring_front_center, ring_rear_left" in stdout and "HD map" in stdout


def _broken_nuscenes(tmp_path: Path, how: str) -> Path:
    root = tmp_path / f"nusc-{how}"
    shutil.copytree(NUSC, root)
    front = sorted((root / "samples" / "CAM_FRONT").glob("*.png"))[0]  # the first sample's
    tables = root / "v1.0-cameras-fixture"
    if how == "missing":
        front.unlink()
    elif how == "unreadable":
        front.write_bytes(b"\xff\xd8\xff\xe0 this is not a JPEG")
    elif how == "uncalibrated":
        rows = json.loads((tables / "calibrated_sensor.json").read_text())
        rows[2]["camera_intrinsic"] = []
        (tables / "calibrated_sensor.json").write_text(json.dumps(rows))
    elif how == "no-calibration-row":
        rows = json.loads((tables / "sample_data.json").read_text())
        next(r for r in rows if "/CAM_BACK/" in r["filename"])["calibrated_sensor_token"] = "f" * 32
        (tables / "sample_data.json").write_text(json.dumps(rows))
    return root


@pytest.mark.parametrize(
    ("how", "fragments"),
    [
        ("missing", ("camera image not found", "CAM_FRONT")),
        ("unreadable", ("is not a readable image",)),
        ("uncalibrated", ("has no usable camera_intrinsic",)),
        ("no-calibration-row", ("CAM_BACK sample_data", "a camera without calibration")),
    ],
)
def test_ipm_bad_dataroot_is_one_line_and_writes_nothing(capsys, tmp_path, how, fragments):
    root = _broken_nuscenes(tmp_path, how)
    out, png = tmp_path / "bev.npy", tmp_path / "bev.png"
    code, _, err = run_cli(capsys, "ipm", "--dataroot", root, "--token", TOKENS[0], "--out", out, "--png", png, *SMALL)
    assert_one_line_error(code, err, *fragments)
    assert not out.exists() and not png.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_ipm_av2_camera_without_calibration(capsys, tmp_path):
    import pyarrow.feather as feather

    log = tmp_path / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    path = log / "calibration" / "egovehicle_SE3_sensor.feather"
    table = feather.read_table(path)
    feather.write_feather(table.filter([n != "ring_rear_left" for n in table.column("sensor_name").to_pylist()]), path)
    out = tmp_path / "bev.npy"
    code, _, err = run_cli(capsys, "ipm", "--av2-log", log, "--timestamp", str(AV2_SWEEP_NS), "--out", out, *SMALL)
    assert_one_line_error(code, err, "ring_rear_left has no calibration", "egovehicle_SE3_sensor.feather")
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (
            ("--dataroot", NUSC, "--token", TOKENS[0], "--cameras", "CAM_FRUNT"),
            ("--cameras: unknown camera", "CAM_FRONT"),
        ),
        (("--dataroot", NUSC, "--token", "nope"), ("unknown sample token",)),
        (("--dataroot", NUSC), ("--token",)),
        (("--av2-log", AV2_LOG, "--timestamp", "soon"), ("integer number of nanoseconds",)),
        (("--av2-log", AV2_LOG, "--timestamp", str(AV2_SWEEP_NS + 1)), ("no ego pose",)),
        (("--av2-log", AV2_LOG, "--timestamp", str(AV2_SWEEP_NS), "--cameras", "CAM_FRONT"), ("unknown camera",)),
        (("--dataroot", NUSC, "--token", TOKENS[0], "--av2-log", AV2_LOG), ("give one sample",)),
        (("--dataroot", NUSC, "--token", TOKENS[0], "--range", "30x15", "--res", "0.7"), ("whole number",)),
    ],
)
def test_ipm_bad_arguments(capsys, tmp_path, args, fragments):
    out = tmp_path / "bev.npy"
    code, _, err = run_cli(capsys, "ipm", *args, "--out", out)
    assert_one_line_error(code, err, *fragments)
    assert not out.exists()


def test_ipm_needs_out(capsys):
    code, _, err = run_cli(capsys, "ipm", "--dataroot", NUSC, "--token", TOKENS[0])
    assert_one_line_error(code, err, "--out")


# -- caches ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nusc_cache(tmp_path_factory, boston_store) -> Path:
    from cli.sdprior import main

    out = tmp_path_factory.mktemp("nusc-cameras") / "cache"
    assert (
        main(
            [str(a) for a in ("cache", "--sdmap", boston_store, "--dataroot", NUSC, "--cameras", "--out", out, *SMALL)]
        )
        == 0
    )
    return out


def test_cache_cameras_nuscenes(nusc_cache):
    ds = CacheDataset(nusc_cache)
    assert ds.has_cameras and ds.has("cameras") and len(ds) == 2
    assert ds.camera_names == (
        "CAM_FRONT_LEFT",
        "CAM_FRONT",
        "CAM_FRONT_RIGHT",
        "CAM_BACK_LEFT",
        "CAM_BACK",
        "CAM_BACK_RIGHT",
    )
    for i in range(len(ds)):
        cams = ds[i]["cameras"]
        frames = nuscenes_cameras(NUSC, None, ds.sample_ids[i])
        assert cams["images"].shape == (6, 360, 640, 3) and cams["images"].dtype == np.uint8
        assert np.array_equal(cams["images"], np.stack(read_images(frames)))
        assert cams["names"] == [f.name for f in frames]
        assert np.allclose(cams["intrinsics"], [f.intrinsic for f in frames])
        assert np.allclose(cams["sample_ego_from_camera"], [f.sample_ego_from_camera for f in frames], atol=1e-12)
        assert np.array_equal(cams["sizes"], [[640, 360]] * 6)
        # frames read back from the cache project as the dataset's own
        back = ds.camera_frames(i)
        assert np.array_equal(ipm(back, read_images(back), ds.grid), ipm(frames, read_images(frames), ds.grid))
    only = CacheDataset(nusc_cache, arrays=["cameras"])[0]
    assert set(only) == {"cameras", "pose", "index", "sample_id", "city"}
    assert "cameras" not in CacheDataset(nusc_cache, arrays=["sd"])[0]
    assert pickle.loads(pickle.dumps(ds))[1]["cameras"]["images"].shape == (6, 360, 640, 3)
    small = ds.read_cameras(0, size=(352, 128))
    assert small["images"].shape == (6, 128, 352, 3) and np.array_equal(small["sizes"], [[352, 128]] * 6)
    assert np.allclose(small["intrinsics"][:, 0, 0], ds[0]["cameras"]["intrinsics"][:, 0, 0] * 352 / 640)


def test_cache_cameras_av2_sizes_differ(tmp_path, capsys, pit_store):
    out = tmp_path / "cache"
    code, stdout, err = run_cli(
        capsys, "cache", "--sdmap", pit_store, "--av2-root", AV2_ROOT, "--cameras", "--out", out, *SMALL
    )
    assert code == 0, err
    assert "cameras: 7 images (7 cameras) of 1 samples" in stdout
    cams = CacheDataset(out)[0]["cameras"]
    assert isinstance(cams["images"], list) and cams["images"][0].shape == (410, 310, 3)  # portrait front camera
    assert [im.shape for im in cams["images"][1:]] == [(310, 410, 3)] * 6
    assert cams["intrinsics"].shape == (7, 3, 3)


def test_cache_cameras_moved_dataset_and_verify(tmp_path, capsys, boston_store):
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    out = tmp_path / "cache"
    code, _, err = run_cli(
        capsys, "cache", "--sdmap", boston_store, "--dataroot", root, "--cameras", "CAM_FRONT", "--out", out, *SMALL
    )
    assert code == 0, err
    moved = tmp_path / "moved"
    root.rename(moved)
    code, _, err = run_cli(capsys, "cache", "verify", out)
    assert code == 1 and "cameras.parquet: 2 of its 2 images are missing" in err
    ds = CacheDataset(out, camera_root=moved)
    assert ds[0]["cameras"]["images"].shape == (1, 360, 640, 3)
    (out / "cameras.parquet").write_bytes(b"PAR1 damaged")
    code, _, err = run_cli(capsys, "cache", "verify", out)
    assert code == 1 and "cameras.parquet is unreadable" in err
    from sdprior.errors import CacheError

    with pytest.raises(CacheError, match="rebuild with --cameras"):
        CacheDataset(out).read_cameras(0)
    (out / "cameras.parquet").unlink()
    with pytest.raises(CacheError, match="no cameras in this cache"):
        CacheDataset(out, arrays=["cameras"])
    assert not CacheDataset(out).has_cameras and "cameras" not in CacheDataset(out)[0]


def test_cache_cameras_bad_inputs_write_nothing(tmp_path, capsys, boston_store):
    root = _broken_nuscenes(tmp_path, "missing")
    out = tmp_path / "cache"
    code, _, err = run_cli(
        capsys, "cache", "--sdmap", boston_store, "--dataroot", root, "--cameras", "--out", out, *SMALL
    )
    assert_one_line_error(code, err, "camera image not found")
    assert not out.exists()
    code, _, err = run_cli(
        capsys, "cache", "--sdmap", boston_store, "--dataroot", NUSC, "--cameras", "CAM_X", "--out", out, *SMALL
    )
    assert_one_line_error(code, err, "--cameras: unknown camera 'CAM_X'")
    assert not out.exists()
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston-seaport\n")
    code, _, err = run_cli(
        capsys, "cache", "--sdmap", boston_store, "--poses", poses, "--cameras", "--out", out, *SMALL
    )
    assert_one_line_error(code, err, "need samples of a dataset with images")
    assert not out.exists()
    code, _, err = run_cli(capsys, "cache", "verify", tmp_path, "--cameras")
    assert_one_line_error(code, err, "--cameras")
