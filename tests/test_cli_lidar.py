"""`sdprior lidar`: the real Argoverse 2 sweep with its HD map and SD prior, the synthetic nuScenes
dataroot, and every bad input as one line with nothing written."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest
from conftest import FIXTURES, assert_no_leftovers, assert_one_line_error, run_cli

from sdprior.grid import EgoGrid
from sdprior.raster import colours
from sdprior.sensors import NuScenesSensorTables, read_av2_sweeps, read_nuscenes_sweeps

NUSC = FIXTURES / "nuscenes_lidar"
AV2_LOG = FIXTURES / "av2_sensor" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
AV2_SWEEP_NS = 315973157959879000


@pytest.fixture(scope="module")
def av2_run(tmp_path_factory, pit_store):
    from cli.sdprior import main

    out = tmp_path_factory.mktemp("lidar")
    argv = ["lidar", "--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS, "--sdmap", pit_store,
            "--out", out / "points.npy", "--png", out / "bev.png"]  # fmt: skip
    import contextlib
    import io

    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main([str(a) for a in argv]) == 0
    return out, stdout.getvalue()


def test_av2_points_file_is_the_sweep(av2_run):
    out, _ = av2_run
    points = np.load(out / "points.npy")
    assert points.dtype == np.float32 and points.shape == (100660, 5)
    np.testing.assert_array_equal(points, read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS))


def test_av2_png_shows_the_hd_map_on_the_road(av2_run):
    """The picture draws the HD classes and SD prior over the points, and the printed points-on-road
    figures say the map lines up: ground returns fall in the drivable area far more often than elevated
    ones, and more so than with the same map misplaced (turned, or moved 10 m north / south: across the
    road, which runs at 19 degrees from east)."""
    import cv2

    from sdprior.hdmap import load_hdmap
    from sdprior.poses.av2 import AV2Log
    from sdprior.sensors.agreement import road_agreement

    out, stdout = av2_run
    image = cv2.imread(str(out / "bev.png"))
    assert image is not None and image.shape[1] == 800  # 400 px patch (60 m @ 0.15) drawn x2
    for colour in (
        colours.HD_CLASS_BGR["boundary"],
        colours.HD_CLASS_BGR["divider"],
        colours.HD_CLASS_BGR["ped_crossing"],
    ):
        assert (image == np.array(colour, dtype=np.uint8)).all(axis=2).sum() > 500, colour
    contrast = float(re.search(r"contrast (\d+\.\d+)", stdout).group(1))
    assert contrast > 1.5, stdout

    points = np.load(out / "points.npy")
    drivable = load_hdmap(AV2_LOG).drivable_area
    pose = AV2Log(AV2_LOG).pose_at(AV2_SWEEP_NS)
    grid = EgoGrid(60.0, 30.0, 0.15)
    aligned = road_agreement(points, drivable, pose, grid)
    assert aligned.contrast == pytest.approx(contrast, abs=0.01)
    for delta in ((0, 0, 90), (0, 0, 180), (0, 10, 0), (0, -10, 0)):
        misplaced = road_agreement(points, drivable, pose + np.array(delta), grid)
        assert misplaced.contrast < aligned.contrast - 0.25, (delta, misplaced)


def test_nuscenes_sample(tmp_path, capsys):
    token = NuScenesSensorTables(NUSC).sample_tokens()[1]
    code, stdout, err = run_cli(
        capsys, "lidar", "--dataroot", NUSC, "--token", token, "--sweeps", "2", "--out", tmp_path / "p.npy",
        "--png", tmp_path / "p.png", "--colour-by", "intensity", "--no-sd", "--range", "30x15", "--res", "0.5",
    )  # fmt: skip
    assert code == 0, err
    assert "240 points from 2 sweep(s) (dt 0.000..0.050 s)" in stdout and "no HD map" in stdout
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), read_nuscenes_sweeps(NUSC, None, token, sweeps=2))
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_nuscenes_sample_with_an_hd_map(tmp_path, capsys):
    import cv2

    token = NuScenesSensorTables(NUSC).sample_tokens()[0]
    hd = FIXTURES / "nuscenes" / "maps" / "expansion" / "boston-seaport.json"
    code, stdout, err = run_cli(
        capsys, "lidar", "--dataroot", NUSC, "--token", token, "--hdmap", hd, "--no-sd", "--out", tmp_path / "p.npy",
        "--png", tmp_path / "p.png", "--range", "60x30", "--res", "0.3",
    )  # fmt: skip
    assert code == 0, err
    assert "HD map boston-seaport.json" in stdout and "contrast n/a" in stdout  # no elevated point in this scene
    image = cv2.imread(str(tmp_path / "p.png"))
    assert (image == np.array(colours.HD_CLASS_BGR["boundary"], dtype=np.uint8)).all(axis=2).sum() > 100


# -- bad input ----------------------------------------------------------------------------------------


def _fails(capsys, tmp_path, *argv, fragments=()):
    code, _, err = run_cli(capsys, "lidar", *argv, "--out", tmp_path / "p.npy", "--png", tmp_path / "p.png")
    assert_one_line_error(code, err, *fragments)
    assert_no_leftovers(tmp_path, "p.npy", "p.png")


def test_unknown_token(tmp_path, capsys):
    _fails(capsys, tmp_path, "--dataroot", NUSC, "--token", "f00", fragments=("unknown sample token 'f00'",))


def test_missing_sweep_file(tmp_path, capsys):
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    tables = NuScenesSensorTables(root)
    token = tables.sample_tokens()[2]
    (root / tables.previous(tables.key_frame(token), 3)[2].filename).unlink()
    _fails(capsys, tmp_path, "--dataroot", root, "--token", token, fragments=("LiDAR sweep file not found",))


def test_pcd_bin_not_a_multiple_of_20(tmp_path, capsys):
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    tables = NuScenesSensorTables(root)
    token = tables.sample_tokens()[0]
    path = root / tables.key_frame(token).filename
    path.write_bytes(path.read_bytes() + b"\0" * 7)
    _fails(capsys, tmp_path, "--dataroot", root, "--token", token, fragments=("not a multiple of 20",))


def test_feather_without_the_columns(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.feather as feather

    log = tmp_path / AV2_LOG.name
    shutil.copytree(AV2_LOG, log)
    feather.write_feather(pa.table({"x": [1.0]}), log / "sensors" / "lidar" / f"{AV2_SWEEP_NS}.feather")
    _fails(capsys, tmp_path, "--av2-log", log, "--timestamp", AV2_SWEEP_NS, fragments=("lacks column(s) y, z",))


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (("--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS, "--sweeps", "0"), "--sweeps must be an integer >= 1"),
        (("--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS + 5), "no lidar sweep at timestamp"),
        (("--av2-log", AV2_LOG, "--timestamp", "soon"), "--timestamp 'soon'"),
        (("--av2-log", AV2_LOG), "--av2-log needs --timestamp"),
        (("--dataroot", NUSC), "--dataroot needs --token"),
        (("--dataroot", NUSC, "--token", "x", "--av2-log", AV2_LOG), "give one sample"),
        (("--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS, "--min-distance", "-2"), "--min-distance must be"),
        (("--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS, "--sdmap", "/nonexistent.parquet"), "nonexistent"),
    ],
)
def test_bad_arguments(tmp_path, capsys, argv, fragment):
    _fails(capsys, tmp_path, *argv, fragments=(fragment,))


def test_outputs_checked_before_reading(tmp_path, capsys):
    code, _, err = run_cli(
        capsys, "lidar", "--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS, "--png", tmp_path / "a.png"
    )
    assert_one_line_error(code, err, "--out")
    code, _, err = run_cli(
        capsys, "lidar", "--av2-log", AV2_LOG, "--timestamp", AV2_SWEEP_NS, "--out", tmp_path / "a.txt"
    )
    assert_one_line_error(code, err, "--out")
    assert_no_leftovers(tmp_path, "a.png", "a.txt")
