"""`sdprior rasterize` and `sdprior gt` end to end on the fixtures, and their one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import AV2_LOG, AV2_SD, BOSTON_MAP, NUSCENES_ROOT, assert_no_leftovers, assert_one_line_error, run_cli

from sdprior.classes import CLASSES
from sdprior.hdmap import load_hdmap
from sdprior.poses.av2 import AV2Log
from sdprior.poses.nuscenes import NuScenesPoses
from sdprior.raster import rasterize, rasterize_hdmap

TOKEN = "6d9867a65ad3f44a760dd7b0e3bd9c6d"  # first sample of scene-sdprior-0001 (synthetic token)


def pit_store(path):
    """A PIT store extracted from the fixture's vector data to ``path`` (``None``: the default store)."""
    from sdprior.osm.extract import extract_store

    return extract_store(city="PIT", osm=AV2_SD / "PIT.geojson", out=path)


def test_rasterize_a_sample_token_with_the_default_store(tmp_path, capsys, boston_sdmap):
    out, png = tmp_path / "r.npy", tmp_path / "r.png"
    status, stdout, _ = run_cli(
        capsys, "rasterize", "--dataroot", NUSCENES_ROOT, "--token", TOKEN, "--out", out, "--png", png
    )
    assert status == 0
    array = np.load(out)
    pose, location = NuScenesPoses(NUSCENES_ROOT).pose(TOKEN)
    assert location == "boston-seaport" and array.shape == (1, 1, 200, 400)
    assert np.array_equal(array, rasterize(boston_sdmap, pose)) and array.any()
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    assert "1 sample(s), boston-seaport" in stdout and f"-> {out}, {png}" in stdout
    assert_no_leftovers(tmp_path)


def test_rasterize_explicit_poses_and_options(tmp_path, capsys, boston_store):
    out = tmp_path / "r.npy"
    status, stdout, _ = run_cli(
        capsys,
        "rasterize",
        "--sdmap",
        boston_store,
        "--pose",
        "1232.8,969.1,49.2",
        "--pose=1300,1000,-90",
        "--range",
        "60x30",
        "--res",
        "0.15",
        "--channels",
        "category",
        "--noise-xy",
        "0.5",
        "--seed",
        "3",
        "--out",
        out,
    )
    assert status == 0 and "(category)" in stdout
    array = np.load(out)
    assert array.shape == (2, 4, 200, 400) and array[0].any()
    expected = rasterize(
        boston_store,
        [[1232.8, 969.1, 49.2], [1300, 1000, -90]],
        range_m=(60, 30),
        resolution=0.15,
        channels="category",
        noise_xy_m=0.5,
        seed=3,
    )
    assert np.array_equal(array, expected)


def test_rasterize_unknown_token(capsys, tmp_path):
    status, _, err = run_cli(
        capsys, "rasterize", "--dataroot", NUSCENES_ROOT, "--token", "0123456789abcdef", "--out", tmp_path / "x.npy"
    )
    assert_one_line_error(status, err, "0123456789abcdef")
    assert_no_leftovers(tmp_path, "x.npy")


def test_rasterize_store_of_another_city(tmp_path, capsys):
    pit = tmp_path / "pit.parquet"
    pit_store(pit)
    out = tmp_path / "r.npy"
    status, _, err = run_cli(
        capsys, "rasterize", "--sdmap", pit, "--dataroot", NUSCENES_ROOT, "--token", TOKEN, "--out", out
    )
    assert_one_line_error(status, err, "boston-seaport", "PIT", "(e.g. --city boston-seaport)")
    assert_no_leftovers(tmp_path, "r.npy")


def test_rasterize_poses_without_a_city_need_a_map(capsys):
    status, _, err = run_cli(capsys, "rasterize", "--pose", "1,2,3")
    assert_one_line_error(status, err, "no SD map: give --sdmap STORE or --city NAME")


def test_rasterize_missing_store(capsys, tmp_path):
    status, _, err = run_cli(capsys, "rasterize", "--sdmap", tmp_path / "none.parquet", "--pose", "1,2,3")
    assert_one_line_error(status, err, "SD-map store not found", "none.parquet")


def test_rasterize_missing_tables(tmp_path, capsys):
    (tmp_path / "v1.0-mini").mkdir()
    status, _, err = run_cli(capsys, "rasterize", "--city", "boston-seaport", "--dataroot", tmp_path, "--token", TOKEN)
    assert_one_line_error(status, err, "sample")


def test_rasterize_city_without_a_store(capsys):
    status, _, err = run_cli(capsys, "rasterize", "--city", "singapore-onenorth", "--pose", "100,100,0")
    assert_one_line_error(status, err, "sdprior extract --city singapore-onenorth")


def test_gt_of_a_nuscenes_sample_with_overlay_png(tmp_path, capsys):
    out, png = tmp_path / "gt.npy", tmp_path / "gt.png"
    status, stdout, _ = run_cli(
        capsys,
        "gt",
        "--dataroot",
        NUSCENES_ROOT,
        "--token",
        TOKEN,
        "--city",
        "boston-seaport",
        "--out",
        out,
        "--png",
        png,
    )
    assert status == 0
    gt = np.load(out)
    hdmap = load_hdmap(BOSTON_MAP)
    pose, _ = NuScenesPoses(NUSCENES_ROOT).pose(TOKEN)
    assert gt.shape == (1, 3, 200, 400) and np.array_equal(gt, rasterize_hdmap(hdmap, pose).semantic)
    assert gt[0, 2].any()  # road boundaries around the ego
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    assert "1 sample(s): ground truth (1, 3, 200, 400) uint8 (divider" in stdout
    assert all(name in stdout for name in CLASSES)


def test_gt_of_an_av2_timestamp_with_instances_and_directions(tmp_path, capsys):
    log = AV2Log(AV2_LOG)
    ts = int(log.timestamps[1000])
    out, inst, dirs = tmp_path / "gt.npy", tmp_path / "i.npy", tmp_path / "d.npy"
    status, _, _ = run_cli(
        capsys,
        "gt",
        "--av2-log",
        AV2_LOG,
        "--timestamp",
        ts,
        "--out",
        out,
        "--instances",
        inst,
        "--directions",
        dirs,
    )
    assert status == 0
    gt, ids, directions = np.load(out), np.load(inst), np.load(dirs)
    assert gt.shape == ids.shape == (1, 3, 200, 400) and directions.shape == (1, 37, 200, 400)
    assert ids.dtype == np.int32 and directions.dtype == np.uint8
    assert ((ids > 0) == (gt > 0)).all() and ids[0, 0].max() > 1
    assert gt[0, 0].any() and gt[0, 2].any()
    expected = rasterize_hdmap(AV2_LOG, log.poses[[1000]], instances=True, directions=True)
    assert np.array_equal(ids, expected.instances) and np.array_equal(directions, expected.directions)


def test_gt_hdmap_of_another_city(capsys):
    status, _, err = run_cli(capsys, "gt", "--hdmap", AV2_LOG, "--dataroot", NUSCENES_ROOT, "--token", TOKEN)
    assert_one_line_error(status, err, "PIT", "boston-seaport")


def test_gt_needs_an_hd_map_for_inline_poses(capsys):
    status, _, err = run_cli(capsys, "gt", "--pose", "1,2,3")
    assert_one_line_error(status, err, "give --hdmap SRC")


def test_gt_unknown_timestamp(capsys):
    status, _, err = run_cli(capsys, "gt", "--av2-log", AV2_LOG, "--timestamp", "123")
    assert_one_line_error(status, err, "123")


@pytest.mark.parametrize("bad", ["120by60", "-5x3"])
def test_bad_range(capsys, bad):
    status, _, err = run_cli(capsys, "rasterize", "--city", "boston-seaport", "--pose", "1,2,3", "--range", bad)
    assert_one_line_error(status, err, "argument --range")


def test_rasterize_samples_of_several_cities_with_their_default_stores(tmp_path, capsys, boston_sdmap):
    """A pose file naming two cities: each row is rasterised with its own city's default store."""
    from sdprior.osm.extract import default_store

    pit_store(None)  # the default store of PIT
    csv = tmp_path / "poses.csv"
    csv.write_text(
        "x,y,yaw_deg,city,sample_id\n1232.8,969.1,49.2,boston-seaport,a\n"
        "1470,211.5,19.2,PIT,b\n1300,1000,-90,boston-seaport,c\n"
    )
    out = tmp_path / "r.npy"
    assert run_cli(capsys, "rasterize", "--poses", csv, "--out", out)[0] == 0
    array = np.load(out)
    assert np.array_equal(array[[0, 2]], rasterize(boston_sdmap, [[1232.8, 969.1, 49.2], [1300, 1000, -90]]))
    assert np.array_equal(array[1], rasterize(default_store("PIT"), [1470, 211.5, 19.2])[0]) and array[1].any()


def test_city_aliases_and_missing_cities_in_a_pose_file(tmp_path, capsys, boston_sdmap):
    """`boston` is boston-seaport's alias: the row uses Boston's store, not another city's."""
    pit_store(None)  # a second default store, so routing matters
    csv = tmp_path / "poses.csv"
    csv.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston\n1470,211.5,19.2,pit\n")
    out = tmp_path / "r.npy"
    assert run_cli(capsys, "rasterize", "--poses", csv, "--out", out)[0] == 0
    assert np.array_equal(np.load(out)[0], rasterize(boston_sdmap, [1232.8, 969.1, 49.2])[0])
    csv.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston\n1470,211.5,19.2,PIT\n1470,211.5,19.2,\n")
    status, _, err = run_cli(capsys, "rasterize", "--poses", csv, "--out", tmp_path / "s.npy")
    assert_one_line_error(status, err, "row 2", "has no city")
    assert_no_leftovers(tmp_path, "s.npy")


def test_gt_thickness_in_metres(tmp_path, capsys):
    ts = str(int(AV2Log(AV2_LOG).timestamps[1000]))
    thin, thick = tmp_path / "a.npy", tmp_path / "b.npy"
    assert run_cli(capsys, "gt", "--av2-log", AV2_LOG, "--timestamp", ts, "--out", thin, "--thickness-m", "0.3")[0] == 0
    assert run_cli(capsys, "gt", "--av2-log", AV2_LOG, "--timestamp", ts, "--out", thick, "--thickness", "5")[0] == 0
    assert 0 < np.load(thin).sum() < 0.6 * np.load(thick).sum()


def test_gt_writes_nothing_when_the_overlay_fails(tmp_path, capsys):
    ts = str(int(AV2Log(AV2_LOG).timestamps[10]))
    out = tmp_path / "gt.npy"
    status, _, err = run_cli(
        capsys,
        "gt",
        "--av2-log",
        AV2_LOG,
        "--timestamp",
        ts,
        "--out",
        out,
        "--png",
        tmp_path / "gt.png",
        "--city",
        "boston-seaport",
    )
    assert_one_line_error(status, err, "PIT", "boston-seaport")
    assert_no_leftovers(tmp_path, "gt.npy", "gt.png")


@pytest.mark.parametrize(
    "extra,fragment",
    [
        (["--thickness", "100000"], "thickness"),
        (["--thickness-m", "1e9"], "thickness"),
        (["--range", "100000x100000", "--res", "0.01"], "pixels"),
        (["--range", "100x60", "--res", "0.7"], "whole number"),
        (["--noise-xy", "-1"], "--noise-xy"),
        (["--out", "r.txt"], ".npy"),
        (["--png", "r.jpg"], ".png"),
    ],
)
def test_bad_raster_options_are_one_line_errors(capsys, extra, fragment, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the relative outputs would land here
    status, _, err = run_cli(capsys, "rasterize", "--city", "boston-seaport", "--pose", "1232.8,969.1,49.2", *extra)
    assert_one_line_error(status, err, fragment)
    assert not list(tmp_path.iterdir())
