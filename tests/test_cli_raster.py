"""`sdprior rasterize` and `sdprior gt` end to end on the fixtures, and their one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import AV2_LOG, AV2_SD, NUSCENES_ROOT

from cli.sdprior import main
from sdprior.hdmap import load_hdmap
from sdprior.poses.av2 import AV2Log
from sdprior.poses.nuscenes import NuScenesPoses
from sdprior.raster.hd import rasterize_hdmap
from sdprior.raster.sd import rasterize

TOKEN = "6d9867a65ad3f44a760dd7b0e3bd9c6d"  # first sample of scene-sdprior-0001 (synthetic token)


def one_line_error(capsys, status, *fragments):
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and err.startswith("sdprior: error: ") and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in err


def test_rasterize_a_sample_token_with_the_default_store(tmp_path, capsys, boston_sdmap):
    out, png = tmp_path / "r.npy", tmp_path / "r.png"
    assert (
        main(["rasterize", "--dataroot", str(NUSCENES_ROOT), "--token", TOKEN, "--out", str(out), "--png", str(png)])
        == 0
    )
    array = np.load(out)
    pose, location = NuScenesPoses(NUSCENES_ROOT).pose(TOKEN)
    assert location == "boston-seaport" and array.shape == (1, 1, 200, 400)
    assert np.array_equal(array, rasterize(boston_sdmap, pose))
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    assert "1 sample(s), boston-seaport" in capsys.readouterr().out


def test_rasterize_explicit_poses_and_options(tmp_path, boston_store):
    out = tmp_path / "r.npy"
    args = [
        "rasterize",
        "--sdmap",
        str(boston_store),
        "--pose",
        "1232.8,969.1,49.2",
        "--pose=1300,1000,-90",
        "--range",
        "60x30",
        "--res",
        "0.15",
        "--channels",
        "category",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    array = np.load(out)
    assert array.shape == (2, 4, 200, 400) and array[0].any()


def test_rasterize_unknown_token(capsys):
    status = main(["rasterize", "--dataroot", str(NUSCENES_ROOT), "--token", "0123456789abcdef", "--out", "x.npy"])
    one_line_error(capsys, status, "0123456789abcdef")


def test_rasterize_store_of_another_city(tmp_path, capsys):
    from sdprior.osm.extract import extract

    pit = tmp_path / "pit.parquet"
    extract(city="PIT", osm=AV2_SD / "PIT.geojson", out=pit)
    out = tmp_path / "r.npy"
    status = main(
        ["rasterize", "--sdmap", str(pit), "--dataroot", str(NUSCENES_ROOT), "--token", TOKEN, "--out", str(out)]
    )
    one_line_error(capsys, status, "boston-seaport", "PIT")
    assert not out.exists()


def test_rasterize_missing_tables(tmp_path, capsys):
    (tmp_path / "v1.0-mini").mkdir()
    status = main(["rasterize", "--city", "boston-seaport", "--dataroot", str(tmp_path), "--token", TOKEN])
    one_line_error(capsys, status, "sample")


def test_rasterize_city_without_a_store(capsys):
    status = main(["rasterize", "--city", "singapore-onenorth", "--pose", "100,100,0"])
    one_line_error(capsys, status, "sdprior extract --city singapore-onenorth")


def test_gt_of_a_nuscenes_sample_with_overlay_png(tmp_path, capsys):
    out, png = tmp_path / "gt.npy", tmp_path / "gt.png"
    assert (
        main(
            [
                "gt",
                "--dataroot",
                str(NUSCENES_ROOT),
                "--token",
                TOKEN,
                "--city",
                "boston-seaport",
                "--out",
                str(out),
                "--png",
                str(png),
            ]
        )
        == 0
    )
    gt = np.load(out)
    hdmap = load_hdmap(NUSCENES_ROOT / "maps" / "expansion" / "boston-seaport.json")
    pose, _ = NuScenesPoses(NUSCENES_ROOT).pose(TOKEN)
    assert gt.shape == (1, 3, 200, 400) and np.array_equal(gt, rasterize_hdmap(hdmap, pose))
    assert gt[0, 2].any()  # road boundaries around the ego
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_gt_of_an_av2_timestamp_with_instances_and_directions(tmp_path):
    log = AV2Log(AV2_LOG)
    ts = int(log.timestamps[1000])
    out, inst, dirs = tmp_path / "gt.npy", tmp_path / "i.npy", tmp_path / "d.npy"
    assert (
        main(
            [
                "gt",
                "--av2-log",
                str(AV2_LOG),
                "--timestamp",
                str(ts),
                "--out",
                str(out),
                "--instances",
                str(inst),
                "--directions",
                str(dirs),
            ]
        )
        == 0
    )
    gt, ids, directions = np.load(out), np.load(inst), np.load(dirs)
    assert gt.shape == ids.shape == (1, 3, 200, 400) and directions.shape == (1, 37, 200, 400)
    assert ((ids > 0) == (gt > 0)).all() and ids[0, 0].max() > 1
    assert gt[0, 0].any() and gt[0, 2].any()


def test_gt_hdmap_of_another_city(tmp_path, capsys):
    status = main(["gt", "--hdmap", str(AV2_LOG), "--dataroot", str(NUSCENES_ROOT), "--token", TOKEN])
    one_line_error(capsys, status, "PIT", "boston-seaport")


def test_gt_unknown_timestamp(capsys):
    status = main(["gt", "--av2-log", str(AV2_LOG), "--timestamp", "123"])
    one_line_error(capsys, status, "123")


@pytest.mark.parametrize("bad", ["120by60", "-5x3"])
def test_bad_range(capsys, bad):
    with pytest.raises(SystemExit) as exc:
        main(["rasterize", "--city", "boston-seaport", "--pose", "1,2,3", "--range", bad])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "argument --range" in err and "Traceback" not in err


def test_rasterize_samples_of_several_cities_with_their_default_stores(tmp_path, boston_sdmap):
    """A pose file naming two cities: each row is rasterised with its own city's default store."""
    from sdprior.osm.extract import extract
    from sdprior.store import load_sdmap

    pit = load_sdmap(extract(city="PIT", osm=AV2_SD / "PIT.geojson").attrs["path"])  # default store of PIT
    csv = tmp_path / "poses.csv"
    csv.write_text(
        "x,y,yaw_deg,city,sample_id\n1232.8,969.1,49.2,boston-seaport,a\n"
        "1470,211.5,19.2,PIT,b\n1300,1000,-90,boston-seaport,c\n"
    )
    out = tmp_path / "r.npy"
    assert main(["rasterize", "--poses", str(csv), "--out", str(out)]) == 0
    array = np.load(out)
    assert np.array_equal(array[[0, 2]], rasterize(boston_sdmap, [[1232.8, 969.1, 49.2], [1300, 1000, -90]]))
    assert np.array_equal(array[1], rasterize(pit, [1470, 211.5, 19.2])[0]) and array[1].any()


def test_city_aliases_and_missing_cities_in_a_pose_file(tmp_path, capsys, boston_sdmap):
    """`boston` is boston-seaport's alias: the row uses Boston's store, not another city's."""
    from sdprior.osm.extract import extract

    extract(city="PIT", osm=AV2_SD / "PIT.geojson")  # a second default store, so routing matters
    csv = tmp_path / "poses.csv"
    csv.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston\n1470,211.5,19.2,pit\n")
    out = tmp_path / "r.npy"
    assert main(["rasterize", "--poses", str(csv), "--out", str(out)]) == 0
    assert np.array_equal(np.load(out)[0], rasterize(boston_sdmap, [1232.8, 969.1, 49.2])[0])
    csv.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston\n1470,211.5,19.2,PIT\n1470,211.5,19.2,\n")
    one_line_error(capsys, main(["rasterize", "--poses", str(csv), "--out", str(tmp_path / "s.npy")]), "row 2")


def test_gt_thickness_in_metres(tmp_path):
    ts = str(int(AV2Log(AV2_LOG).timestamps[1000]))
    thin, thick = tmp_path / "a.npy", tmp_path / "b.npy"
    assert main(["gt", "--av2-log", str(AV2_LOG), "--timestamp", ts, "--out", str(thin), "--thickness-m", "0.3"]) == 0
    assert main(["gt", "--av2-log", str(AV2_LOG), "--timestamp", ts, "--out", str(thick), "--thickness", "5"]) == 0
    assert np.load(thin).sum() < 0.6 * np.load(thick).sum()


def test_gt_writes_nothing_when_the_overlay_fails(tmp_path, capsys):
    ts = str(int(AV2Log(AV2_LOG).timestamps[10]))
    out = tmp_path / "gt.npy"
    status = main(
        [
            "gt",
            "--av2-log",
            str(AV2_LOG),
            "--timestamp",
            ts,
            "--out",
            str(out),
            "--png",
            str(tmp_path / "gt.png"),
            "--city",
            "boston-seaport",
        ]
    )
    one_line_error(capsys, status, "PIT", "boston-seaport")
    assert not out.exists() and not (tmp_path / "gt.png").exists()


@pytest.mark.parametrize(
    "extra,fragment",
    [
        (["--thickness", "100000"], "thickness"),
        (["--thickness-m", "1e9"], "thickness"),
        (["--range", "100000x100000", "--res", "0.01"], "pixels"),
        (["--range", "100x60", "--res", "0.7"], "whole number"),
        (["--out", "r.txt"], ".npy"),
        (["--png", "r.jpg"], ".png"),
    ],
)
def test_bad_raster_options_are_one_line_errors(capsys, extra, fragment, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    status = main(["rasterize", "--city", "boston-seaport", "--pose", "1232.8,969.1,49.2", *extra])
    one_line_error(capsys, status, fragment)
    assert not list(tmp_path.iterdir())
