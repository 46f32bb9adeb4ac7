"""`sdprior cache --lidar`: per-sample LiDAR recipes in lidar.parquet, CacheDataset points, verify, bad input."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import FIXTURES, assert_one_line_error, run_cli

from sdprior import CacheDataset
from sdprior.sensors import NuScenesSensorTables, read_av2_sweeps, read_nuscenes_sweeps

NUSC = FIXTURES / "nuscenes_lidar"
AV2_ROOT = FIXTURES / "av2_sensor"
AV2_LOG = AV2_ROOT / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
AV2_SWEEP_NS = 315973157959879000
SMALL = ("--range", "30x15", "--res", "0.5")


@pytest.fixture(scope="module")
def nusc_cache(tmp_path_factory, boston_store) -> Path:
    from cli.sdprior import main

    out = tmp_path_factory.mktemp("nusc-lidar") / "cache"
    argv = ["cache", "--sdmap", boston_store, "--dataroot", NUSC, "--lidar", "--sweeps", "2", "--out", out, *SMALL]
    assert main([str(a) for a in argv]) == 0
    return out


def test_nuscenes_cache_points_equal_direct_reads(nusc_cache):
    ds = CacheDataset(nusc_cache)
    tables = NuScenesSensorTables(NUSC)
    assert ds.has_points and ds.has("points") and len(ds) == 5
    assert ds.lidar_root == NUSC.resolve()
    for i in range(len(ds)):
        item = ds[i]
        expected = read_nuscenes_sweeps(NUSC, None, ds.sample_ids[i], sweeps=2)
        np.testing.assert_array_equal(item["points"], expected)
        np.testing.assert_array_equal(ds.read_points(i), expected)
        assert item["points"].dtype == np.float32 and item["points"].shape[1] == 5
        assert ds.lidar_recipe(i).files[0] == tables.key_frame(ds.sample_ids[i]).filename
    # workers get a picklable dataset that reads the same points
    again = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(again[3]["points"], ds[3]["points"])


def test_arrays_select_points(nusc_cache):
    assert "points" not in CacheDataset(nusc_cache, arrays=["sd"])[0]
    only = CacheDataset(nusc_cache, arrays=["points"])[1]
    assert set(only) == {"points", "pose", "index", "sample_id", "city"}


def test_dataset_moved_is_read_from_lidar_root(nusc_cache, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(NUSC, moved)
    ds = CacheDataset(nusc_cache, lidar_root=moved)
    np.testing.assert_array_equal(ds.read_points(2), CacheDataset(nusc_cache).read_points(2))


def test_av2_cache_with_lidar_hd_and_verify(tmp_path, pit_store, capsys):
    out = tmp_path / "av2"
    code, stdout, err = run_cli(
        capsys,
        "cache",
        "--sdmap",
        pit_store,
        "--av2-root",
        AV2_ROOT,
        "--hdmap",
        "auto",
        "--lidar",
        "--out",
        out,
        *SMALL,
    )
    assert code == 0, err
    assert "LiDAR: 1 sweep files of 1 samples" in stdout
    ds = CacheDataset(out)
    item = ds[0]
    assert {"sd", "gt", "points"} <= set(item)
    np.testing.assert_array_equal(item["points"], read_av2_sweeps(AV2_LOG, AV2_SWEEP_NS))
    assert ds.lidar_recipe(0).files == (f"val/{AV2_LOG.name}/sensors/lidar/{AV2_SWEEP_NS}.feather",)
    code, stdout, err = run_cli(capsys, "cache", "verify", out)
    assert code == 0 and "all 1 chunks OK" in stdout, err


def test_verify_reports_a_missing_sweep_file(tmp_path, nusc_cache, capsys, boston_store):
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    out = tmp_path / "cache"
    code, _, err = run_cli(
        capsys, "cache", "--sdmap", boston_store, "--dataroot", root, "--lidar", "--out", out, *SMALL
    )
    assert code == 0, err
    victim = root / CacheDataset(out).lidar_recipe(1).files[1]  # an older sweep of sample 1
    victim.unlink()
    code, _, err = run_cli(capsys, "cache", "verify", out)
    assert code == 1
    assert "lidar.parquet: 1 of its" in err and victim.name in err


def test_recipes_are_small(nusc_cache):
    size = (nusc_cache / "lidar.parquet").stat().st_size
    assert size < 20_000  # 5 samples x 2 sweeps; the per-sample figure at scale is in benchmarks/lidar_io.py


def _sample(i: int) -> str:
    return NuScenesSensorTables(NUSC).sample_tokens()[i]


# -- bad input: one line, nothing written ---------------------------------------------------------------


def test_lidar_needs_a_dataset(tmp_path, capsys, boston_store):
    poses = tmp_path / "p.csv"
    poses.write_text("x,y,yaw_deg\n1232.8,969.1,49\n")
    out = tmp_path / "c"
    code, _, err = run_cli(capsys, "cache", "--sdmap", boston_store, "--poses", poses, "--lidar", "--out", out, *SMALL)
    assert_one_line_error(code, err, "--dataroot or --av2-root")
    assert not out.exists()


def test_missing_sweep_file_at_build_writes_nothing(tmp_path, capsys, boston_store):
    root = tmp_path / "nusc"
    shutil.copytree(NUSC, root)
    victim = root / NuScenesSensorTables(root).previous(NuScenesSensorTables(root).key_frame(_sample(1)), 2)[1].filename
    victim.unlink()
    out = tmp_path / "c"
    code, _, err = run_cli(
        capsys, "cache", "--sdmap", boston_store, "--dataroot", root, "--lidar", "--out", out, *SMALL
    )
    assert_one_line_error(code, err, "LiDAR sweep file not found", victim.name)
    assert not out.exists()


@pytest.mark.parametrize(
    ("flags", "fragment"),
    [(("--lidar", "--sweeps", "0"), "--sweeps must be an integer >= 1"), (("--sweeps", "2"), "--sweeps goes with --lidar"),
     (("--lidar", "--min-distance", "-1"), "--min-distance must be")],
)  # fmt: skip
def test_bad_lidar_flags(tmp_path, capsys, boston_store, flags, fragment):
    out = tmp_path / "c"
    code, _, err = run_cli(capsys, "cache", "--sdmap", boston_store, "--dataroot", NUSC, *flags, "--out", out, *SMALL)
    assert_one_line_error(code, err, fragment)
    assert not out.exists()


def test_points_from_a_cache_without_lidar(tmp_path, capsys, boston_store):
    out = tmp_path / "c"
    code, _, err = run_cli(capsys, "cache", "--sdmap", boston_store, "--dataroot", NUSC, "--out", out, *SMALL)
    assert code == 0, err
    ds = CacheDataset(out)
    assert not ds.has_points and "points" not in ds[0] and ds.lidar_root is None
    from sdprior.errors import CacheError

    with pytest.raises(CacheError, match="no points in this cache"):
        ds.read_points(0)
    with pytest.raises(CacheError, match="no points in this cache"):
        CacheDataset(out, arrays=["points"])
