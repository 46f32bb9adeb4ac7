"""Training caches: contents, resume after a kill, shards, configuration checks, verify, CacheDataset."""

from __future__ import annotations

import pickle
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import NUSCENES_ROOT, REPO

from cli.sdprior import main
from sdprior.cache import CacheConfig, CacheDataset, build_cache, verify_cache
from sdprior.errors import CacheError
from sdprior.poses.nuscenes import NuScenesPoses
from sdprior.raster.sd import rasterize


@pytest.fixture(scope="module")
def samples():
    return NuScenesPoses(NUSCENES_ROOT).pose_set()


def stores(boston_store):
    return {"boston-seaport": boston_store}


def test_cache_holds_the_rasters_of_every_sample(tmp_path, samples, boston_store, boston_sdmap):
    config = CacheConfig(chunk_size=16, noise_xy_m=0.5, noise_yaw_deg=1.0, seed=3)
    summary = build_cache(tmp_path / "c", samples, stores(boston_store), config, progress=False)
    assert summary["chunks"] == -(-len(samples) // 16) and summary["built"] == summary["chunks"]
    ds = CacheDataset(tmp_path / "c")
    assert len(ds) == len(samples)
    direct = rasterize(boston_sdmap, samples.poses, noise_xy_m=0.5, noise_yaw_deg=1.0, seed=3)
    stacked = np.stack([ds[i]["sd"] for i in range(len(ds))])
    assert np.array_equal(stacked, direct)
    item = ds[7]
    assert item["sample_id"] == samples.sample_ids[7] and item["city"] == "boston-seaport"
    assert np.allclose(item["pose"], samples.poses[7])
    assert stacked.any()


def test_rebuild_with_same_config_reuses_everything(tmp_path, samples, boston_store):
    build_cache(tmp_path / "c", samples, stores(boston_store), CacheConfig(chunk_size=32), progress=False)
    again = build_cache(tmp_path / "c", samples, stores(boston_store), CacheConfig(chunk_size=32), progress=False)
    assert again["built"] == 0 and again["skipped"] == again["chunks"]


def test_another_configuration_is_never_silently_reused(tmp_path, samples, boston_store):
    build_cache(tmp_path / "c", samples, stores(boston_store), CacheConfig(chunk_size=32), progress=False)
    with pytest.raises(CacheError, match="another configuration.*config"):
        build_cache(
            tmp_path / "c", samples, stores(boston_store), CacheConfig(chunk_size=32, resolution=0.15), progress=False
        )


def test_shards_build_one_cache_together(tmp_path, samples, boston_store):
    for i in range(3):
        build_cache(
            tmp_path / "sharded", samples, stores(boston_store), CacheConfig(chunk_size=8), shard=(i, 3), progress=False
        )
        if i == 0:
            with pytest.raises(CacheError, match="incomplete"):
                CacheDataset(tmp_path / "sharded")
    build_cache(tmp_path / "whole", samples, stores(boston_store), CacheConfig(chunk_size=8), progress=False)
    a, b = CacheDataset(tmp_path / "sharded"), CacheDataset(tmp_path / "whole")
    assert all(np.array_equal(a[i]["sd"], b[i]["sd"]) for i in range(len(a)))
    assert verify_cache(tmp_path / "sharded")["ok"] == verify_cache(tmp_path / "sharded")["chunks"]


def test_two_workers_give_the_same_cache(tmp_path, samples, boston_store):
    build_cache(tmp_path / "w2", samples, stores(boston_store), CacheConfig(chunk_size=8), workers=2, progress=False)
    build_cache(tmp_path / "w1", samples, stores(boston_store), CacheConfig(chunk_size=8), progress=False)
    a, b = CacheDataset(tmp_path / "w2"), CacheDataset(tmp_path / "w1")
    assert all(np.array_equal(a[i]["sd"], b[i]["sd"]) for i in range(len(a)))


def test_resume_after_a_killed_build(tmp_path, boston_store):
    """Kill the CLI mid-build, rerun the same command: it finishes, and the cache equals a clean one."""
    out = tmp_path / "killed"
    command = [
        sys.executable,
        "-m",
        "cli.sdprior",
        "cache",
        "--sdmap",
        str(boston_store),
        "--dataroot",
        str(NUSCENES_ROOT),
        "--out",
        str(out),
        "--chunk-size",
        "1",
        "--res",
        "0.15",
        "--range",
        "120x60",
    ]
    proc = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list((out / "chunks").glob("*.json"))) < 3:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list((out / "chunks").glob("*.json")))
    report = verify_cache(out, progress=False)
    assert report["missing"] and not report["corrupt"]  # interrupted, but no chunk looks complete when it is not
    with pytest.raises(CacheError, match="incomplete"):
        CacheDataset(out)
    finished = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    assert f"already done {done_before}" in finished.stdout
    assert not list((out / "chunks").glob(".*"))  # no temporary left behind
    clean = tmp_path / "clean"
    assert main(command[3:-6] + ["--out", str(clean), "--chunk-size", "1", "--res", "0.15", "--range", "120x60"]) == 0
    a, b = CacheDataset(out), CacheDataset(clean)
    assert all(np.array_equal(a[i]["sd"], b[i]["sd"]) for i in range(len(a)))


def test_verify_finds_corrupt_and_missing_chunks(tmp_path, samples, boston_store, capsys):
    out = tmp_path / "c"
    build_cache(out, samples, stores(boston_store), CacheConfig(chunk_size=16), progress=False)
    assert main(["cache", "verify", str(out)]) == 0
    chunk = out / "chunks" / "sd-00001.npy"
    data = bytearray(chunk.read_bytes())
    data[-10] ^= 0xFF
    chunk.write_bytes(bytes(data))
    (out / "chunks" / "00002.json").unlink()
    report = verify_cache(out, progress=False)
    assert report["missing"] == [2] and [c["chunk"] for c in report["corrupt"]] == [1]
    assert main(["cache", "verify", str(out)]) == 1
    assert "1 missing, 1 corrupt" in capsys.readouterr().out


def test_store_of_another_city_is_refused(tmp_path, samples, capsys):
    from conftest import AV2_SD

    from sdprior.osm.extract import extract

    pit = tmp_path / "pit.parquet"
    extract(city="PIT", osm=AV2_SD / "PIT.geojson", out=pit)
    status = main(["cache", "--sdmap", str(pit), "--dataroot", str(NUSCENES_ROOT), "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert status == 2 and "boston-seaport" in err and "PIT" in err and not (tmp_path / "c").exists()


def test_cache_dataset_pickles_for_dataloader_workers(tmp_path, samples, boston_store):
    build_cache(tmp_path / "c", samples, stores(boston_store), CacheConfig(chunk_size=16), progress=False)
    ds = CacheDataset(tmp_path / "c")
    _ = ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert np.array_equal(clone[3]["sd"], ds[3]["sd"])
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_not_a_cache(tmp_path, capsys):
    with pytest.raises(CacheError, match="not an sdprior cache"):
        CacheDataset(tmp_path)
    (tmp_path / "stuff.txt").write_text("x")
    assert main(["cache", "--city", "boston-seaport", "--dataroot", str(NUSCENES_ROOT), "--out", str(tmp_path)]) == 2
    assert "not an sdprior cache" in capsys.readouterr().err


def test_av2_root_uses_lidar_sweeps_and_each_logs_own_map(tmp_path, capsys):
    """A split root with one log that has sensors/lidar/: one sample per sweep, GT from the log's map."""
    import shutil

    from conftest import AV2_LOG, AV2_SD

    from sdprior.osm.extract import extract
    from sdprior.poses.av2 import AV2Log

    root = tmp_path / "av2" / "val"
    log_dir = root / AV2_LOG.name
    shutil.copytree(AV2_LOG, log_dir)
    stamps = AV2Log(log_dir).timestamps[::100][:12]
    (log_dir / "sensors" / "lidar").mkdir(parents=True)
    for ts in stamps:
        (log_dir / "sensors" / "lidar" / f"{ts}.feather").write_bytes(b"")
    pit = tmp_path / "pit.parquet"
    extract(city="PIT", osm=AV2_SD / "PIT.geojson", out=pit)
    out = tmp_path / "cache"
    assert (
        main(["cache", "--sdmap", str(pit), "--av2-root", str(tmp_path / "av2"), "--hdmap", "auto", "--out", str(out)])
        == 0
    )
    ds = CacheDataset(out)
    assert len(ds) == len(stamps) and ds[0]["gt"].shape == (3, 200, 400) and ds[0]["gt"].any()
    assert ds[3]["sample_id"] == f"{AV2_LOG.name}_{stamps[3]}" and ds[3]["city"] == "PIT"


def test_nuscenes_cache_with_ground_truth(tmp_path, samples, boston_store):
    from sdprior.hdmap import load_hdmap
    from sdprior.raster.hd import rasterize_hdmap

    out = tmp_path / "c"
    assert (
        main(
            [
                "cache",
                "--sdmap",
                str(boston_store),
                "--dataroot",
                str(NUSCENES_ROOT),
                "--hdmap",
                "auto",
                "--out",
                str(out),
                "--chunk-size",
                "32",
            ]
        )
        == 0
    )
    ds = CacheDataset(out)
    assert set(ds.arrays) == {"sd", "gt"}
    expected = rasterize_hdmap(load_hdmap(NUSCENES_ROOT / "maps" / "expansion" / "boston-seaport.json"), samples.poses)
    assert np.array_equal(np.stack([ds[i]["gt"] for i in range(len(ds))]), expected)
    assert CacheDataset(out, arrays=["gt"])[0].keys() >= {"gt", "pose"}
    with pytest.raises(CacheError, match="no array"):
        CacheDataset(out, arrays=["depth"])


def test_lane_poses_turn_one_av2_log_into_many_patches(tmp_path, capsys):
    from conftest import AV2_LOG, AV2_SD

    from sdprior.hdmap import load_hdmap, sample_lane_poses
    from sdprior.osm.extract import extract

    pit = tmp_path / "pit.parquet"
    extract(city="PIT", osm=AV2_SD / "PIT.geojson", out=pit)
    out = tmp_path / "lanes"
    assert (
        main(
            [
                "cache",
                "--sdmap",
                str(pit),
                "--lane-poses",
                "10",
                "--hdmap",
                str(AV2_LOG),
                "--out",
                str(out),
                "--range",
                "60x30",
                "--res",
                "0.15",
            ]
        )
        == 0
    )
    expected = sample_lane_poses(load_hdmap(AV2_LOG), spacing_m=10, seed=0)
    ds = CacheDataset(out)
    assert len(ds) == len(expected) > 300 and np.allclose(ds.poses, expected)
    assert ds[0]["gt"].shape == (3, 200, 400) and np.mean([ds[i]["gt"].any() for i in range(0, len(ds), 25)]) == 1.0
    assert main(["cache", "--sdmap", str(pit), "--lane-poses", "10", "--out", str(tmp_path / "x")]) == 2
    assert "--lane-poses needs --hdmap" in capsys.readouterr().err


def test_cache_items_collate_without_a_city_and_are_writable(tmp_path, boston_store):
    from sdprior.poses.poseset import PoseSet

    samples = PoseSet(np.array([[1232.8, 969.1, 49.2], [1300.0, 1000.0, -90.0]]))  # no city
    build_cache(tmp_path / "c", samples, {None: boston_store}, CacheConfig(chunk_size=1), progress=False)
    item = CacheDataset(tmp_path / "c")[0]
    assert item["city"] == "" and item["sd"].flags.writeable
    view = CacheDataset(tmp_path / "c", copy=False)[0]
    assert not view["sd"].flags.writeable and np.array_equal(view["sd"], item["sd"])


def test_malformed_records_and_manifests_are_reported_not_crashed(tmp_path, samples, boston_store):
    out = tmp_path / "c"
    build_cache(out, samples, stores(boston_store), CacheConfig(chunk_size=32), progress=False)
    (out / "chunks" / "00001.json").write_text("[1, 2]")
    report = verify_cache(out, progress=False)
    assert [c["chunk"] for c in report["corrupt"]] == [1] and "malformed" in report["corrupt"][0]["problem"]
    with pytest.raises(CacheError, match="incomplete"):
        CacheDataset(out)
    again = build_cache(out, samples, stores(boston_store), CacheConfig(chunk_size=32), progress=False)
    assert again["built"] == 1 and verify_cache(out, progress=False)["ok"] == again["chunks"]
    manifest = out / "manifest.json"
    manifest.write_text('{"format": "sdprior-cache", "format_version": 1}')
    with pytest.raises(CacheError, match="lacks n_chunks"):
        verify_cache(out, progress=False)


def test_out_is_a_file_or_a_directory_another_shard_just_started(tmp_path, samples, boston_store):
    afile = tmp_path / "cache.npy"
    afile.write_bytes(b"x")
    with pytest.raises(CacheError, match="is a file"):
        build_cache(afile, samples, stores(boston_store), progress=False)
    starting = tmp_path / "starting"
    (starting / "chunks").mkdir(parents=True)  # what a shard that started a moment earlier has made so far
    (starting / ".index.parquet.tmp").write_bytes(b"")
    build_cache(starting, samples, stores(boston_store), CacheConfig(chunk_size=32), shard=(1, 2), progress=False)
    assert (starting / "manifest.json").is_file()
