"""Training caches: contents, resume after a kill, shards, workers, configuration checks, verify, the CLI."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import (
    AV2_LOG,
    AV2_SD,
    BOSTON_MAP,
    NUSCENES_ROOT,
    REPO,
    assert_no_leftovers,
    assert_one_line_error,
    run_cli,
)

from sdprior.cache import CacheConfig, CacheDataset, build_cache, verify_cache
from sdprior.cache.layout import FORMAT_VERSION
from sdprior.errors import CacheError, ConfigError
from sdprior.raster.sd import rasterize


@pytest.fixture(scope="module")
def pit_store(tmp_path_factory):
    from sdprior.osm.extract import extract
    from sdprior.store import write_sdmap_store

    pit = tmp_path_factory.mktemp("pit") / "pit.parquet"
    write_sdmap_store(extract("PIT", AV2_SD / "PIT.geojson"), pit)
    return pit


def stores(boston_store):
    return {"boston-seaport": boston_store}


def arrays_of(path, names=None):
    """Every sample of a cache, stacked per array."""
    ds = CacheDataset(path, arrays=names)
    return {name: np.stack([ds[i][name] for i in range(len(ds))]) for name in ds.arrays}


def assert_same_cache(a, b):
    left, right = arrays_of(a), arrays_of(b)
    assert left.keys() == right.keys()
    for name in left:
        assert np.array_equal(left[name], right[name]), name


def test_cache_holds_the_rasters_of_every_sample(tmp_path, nuscenes_samples, boston_store, boston_sdmap):
    config = CacheConfig.make(chunk_size=16, noise_xy_m=0.5, noise_yaw_deg=1.0, seed=3)
    summary = build_cache(tmp_path / "c", nuscenes_samples, stores(boston_store), config, progress=False)
    assert summary == {
        "chunks": -(-len(nuscenes_samples) // 16),
        "built": -(-len(nuscenes_samples) // 16),
        "skipped": 0,
        "shard": "0/1",
        "samples": len(nuscenes_samples),
    }
    ds = CacheDataset(tmp_path / "c")
    assert len(ds) == len(nuscenes_samples) and ds.arrays == ["sd"]
    stacked = np.stack([ds[i]["sd"] for i in range(len(ds))])
    direct = rasterize(boston_sdmap, nuscenes_samples.poses, noise_xy_m=0.5, noise_yaw_deg=1.0, seed=3)
    assert stacked.any() and np.array_equal(stacked, direct)
    assert not np.array_equal(stacked, rasterize(boston_sdmap, nuscenes_samples.poses))  # the noise was applied
    item = ds[7]
    assert (
        item["sample_id"] == nuscenes_samples.sample_ids[7] and item["city"] == "boston-seaport" and item["index"] == 7
    )
    assert np.array_equal(item["pose"], nuscenes_samples.poses[7])  # the true pose, not the noisy one


def test_manifest_stores_spec_and_noise_as_they_are(tmp_path, nuscenes_samples, boston_store):
    config = CacheConfig.make(range_m=(60, 30), resolution=0.15, thickness_m=0.6, noise_xy_m=0.25, seed=9)
    build_cache(tmp_path / "c", nuscenes_samples, stores(boston_store), config, progress=False)
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["format_version"] == FORMAT_VERSION
    assert manifest["config"]["spec"] == config.spec.to_dict()
    assert manifest["config"]["noise"] == config.noise.to_dict()
    assert manifest["config"] == config.to_dict() and CacheConfig.from_dict(manifest["config"]) == config
    assert config.spec.thickness_px == 4 and manifest["arrays"]["sd"]["shape"] == [1, 200, 400]
    assert manifest["stores"]["boston-seaport"]["path"] == str(boston_store.resolve())


def test_cache_config_defaults_come_from_settings():
    from sdprior import settings
    from sdprior.grid import PoseNoise, RasterSpec

    config = CacheConfig()
    assert config.spec == RasterSpec() and config.noise == PoseNoise()
    assert config.spec.grid.range_m == settings.DEFAULT_RANGE_M
    assert config.spec.thickness_px == settings.DEFAULT_THICKNESS_PX
    assert config == CacheConfig.make()
    assert config.hd_targets == ("gt",)
    assert CacheConfig.make(instances=True, directions=True).hd_targets == ("gt", "instances", "directions")
    for bad, name in (({"chunk_size": 0}, "chunk_size"), ({"resolution": -1}, "resolution"), ({"seed": -2}, "seed")):
        with pytest.raises(ConfigError, match=name):
            CacheConfig.make(**bad)


def test_rebuild_with_same_config_reuses_everything(tmp_path, nuscenes_samples, boston_store):
    build_cache(tmp_path / "c", nuscenes_samples, stores(boston_store), CacheConfig.make(chunk_size=32), progress=False)
    again = build_cache(
        tmp_path / "c", nuscenes_samples, stores(boston_store), CacheConfig.make(chunk_size=32), progress=False
    )
    assert again["built"] == 0 and again["skipped"] == again["chunks"] == 3


def test_another_configuration_is_never_silently_reused(tmp_path, nuscenes_samples, boston_store):
    out = tmp_path / "c"
    build_cache(out, nuscenes_samples, stores(boston_store), CacheConfig.make(chunk_size=32), progress=False)
    with pytest.raises(
        CacheError,
        match=r"another configuration \(config\.spec\.resolution, arrays\.sd\.shape, arrays\.sd\.stored_shape differ\)",
    ):
        build_cache(
            out,
            nuscenes_samples,
            stores(boston_store),
            CacheConfig.make(chunk_size=32, resolution=0.15),
            progress=False,
        )
    with pytest.raises(CacheError, match=r"\(config\.noise\.seed differ\)"):
        build_cache(
            out, nuscenes_samples, stores(boston_store), CacheConfig.make(chunk_size=32, seed=1), progress=False
        )
    with pytest.raises(
        CacheError, match=r"\(config\.instances, hd_sha256, samples_sha256, arrays\.gt, arrays\.instances differ\)"
    ):
        build_cache(
            out,
            nuscenes_samples,
            stores(boston_store),
            CacheConfig.make(chunk_size=32, instances=True),
            hd_sources=[BOSTON_MAP] * len(nuscenes_samples),
            progress=False,
        )


def test_library_errors_name_the_parameter(tmp_path, nuscenes_samples, boston_store):
    out = tmp_path / "c"
    with pytest.raises(ConfigError, match="workers"):
        build_cache(out, nuscenes_samples, stores(boston_store), workers=0, progress=False)
    with pytest.raises(ConfigError, match="shard"):
        build_cache(out, nuscenes_samples, stores(boston_store), shard=(3, 3), progress=False)
    with pytest.raises(ConfigError, match="hdmap"):
        build_cache(out, nuscenes_samples, stores(boston_store), CacheConfig.make(directions=True), progress=False)
    assert not out.exists()


def test_shards_build_one_cache_together(tmp_path, nuscenes_samples, boston_store):
    config = CacheConfig.make(range_m=(60, 30), chunk_size=8, instances=True, directions=True)
    hd = [BOSTON_MAP] * len(nuscenes_samples)
    for i in range(3):
        summary = build_cache(
            tmp_path / "sharded", nuscenes_samples, stores(boston_store), config, hd, shard=(i, 3), progress=False
        )
        assert summary["built"] == len(range(i, summary["chunks"], 3)) and summary["shard"] == f"{i}/3"
        if i == 0:
            with pytest.raises(CacheError, match="incomplete"):
                CacheDataset(tmp_path / "sharded")
    build_cache(tmp_path / "whole", nuscenes_samples, stores(boston_store), config, hd, progress=False)
    assert CacheDataset(tmp_path / "whole").arrays == ["sd", "gt", "instances", "directions"]
    assert_same_cache(tmp_path / "sharded", tmp_path / "whole")
    report = verify_cache(tmp_path / "sharded", progress=False)
    assert report == {"chunks": 9, "ok": 9, "missing": [], "corrupt": [], "problems": []}


def test_two_workers_give_the_same_cache_with_every_target(tmp_path, nuscenes_samples, boston_store):
    config = CacheConfig.make(range_m=(60, 30), chunk_size=8, instances=True, directions=True)
    hd = [BOSTON_MAP] * len(nuscenes_samples)
    build_cache(tmp_path / "w2", nuscenes_samples, stores(boston_store), config, hd, workers=2, progress=False)
    build_cache(tmp_path / "w1", nuscenes_samples, stores(boston_store), config, hd, progress=False)
    assert CacheDataset(tmp_path / "w2").arrays == ["sd", "gt", "instances", "directions"]
    assert_same_cache(tmp_path / "w2", tmp_path / "w1")


def test_resume_after_a_killed_build(tmp_path, boston_store, capsys):
    """Kill the CLI mid-build, rerun the same command: it finishes, and the cache equals a clean one."""
    out = tmp_path / "killed"
    options = ["--sdmap", str(boston_store), "--dataroot", str(NUSCENES_ROOT), "--hdmap", "auto"]
    options += ["--instances", "--directions", "--chunk-size", "1", "--range", "60x30"]
    command = [sys.executable, "-m", "cli.sdprior", "cache", *options, "--out", str(out)]
    proc = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list((out / "chunks").glob("*.json"))) < 3:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list((out / "chunks").glob("*.json")))
    assert done_before >= 3
    report = verify_cache(out, progress=False)
    assert report["missing"] and not report["corrupt"]  # interrupted, but no chunk looks complete when it is not
    with pytest.raises(CacheError, match="incomplete"):
        CacheDataset(out)
    finished = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    assert f"already done {done_before}" in finished.stdout
    assert_no_leftovers(out / "chunks")  # no temporary left behind
    assert_no_leftovers(out)  # nor the lock file
    clean = tmp_path / "clean"
    assert run_cli(capsys, "cache", *options, "--out", clean)[0] == 0
    assert_same_cache(out, clean)
    assert verify_cache(out, progress=False)["ok"] == 70


def test_verify_finds_corrupt_and_missing_chunks_and_a_rerun_rebuilds_exactly_them(
    tmp_path, nuscenes_samples, boston_store, capsys
):
    out = tmp_path / "c"
    config = CacheConfig.make(range_m=(60, 30), chunk_size=16, instances=True, directions=True)
    hd = [BOSTON_MAP] * len(nuscenes_samples)
    build_cache(out, nuscenes_samples, stores(boston_store), config, hd, progress=False)
    status, printed, _ = run_cli(capsys, "cache", "verify", out)
    assert status == 0 and printed.strip() == f"{out}: all 5 chunks OK"
    clean = {p.name: p.read_bytes() for p in (out / "chunks").iterdir()}
    for name, chunk in (("sd", 1), ("directions", 3)):
        path = out / "chunks" / f"{name}-{chunk:05d}.npy"
        data = bytearray(path.read_bytes())
        data[-10] ^= 0xFF
        path.write_bytes(bytes(data))
    (out / "chunks" / "instances-00004.npy").unlink()
    (out / "chunks" / "00002.json").unlink()
    report = verify_cache(out, progress=False)
    assert report["missing"] == [2] and report["ok"] == 1 and report["problems"] == []
    assert [(c["chunk"], c["array"], c["problem"]) for c in report["corrupt"]] == [
        (1, "sd", "sha256 mismatch"),
        (3, "directions", "sha256 mismatch"),
        (4, "instances", "array file missing"),
    ]
    status, printed, err = run_cli(capsys, "cache", "verify", out)
    lines = err.splitlines()
    assert status == 1 and json.loads(printed)["missing"] == [2]
    assert lines[:4] == [
        f"sdprior: {out}: chunk 1: sd: sha256 mismatch",
        f"sdprior: {out}: chunk 2: completion record missing (not built, or interrupted)",
        f"sdprior: {out}: chunk 3: directions: sha256 mismatch",
        f"sdprior: {out}: chunk 4: instances: array file missing",
    ]
    assert len(lines) == 5 and "1 of 5 chunks OK, 1 missing, 3 corrupt; rerun the build command" in lines[4]
    again = build_cache(out, nuscenes_samples, stores(boston_store), config, hd, progress=False)
    assert (again["built"], again["skipped"]) == (4, 1)  # exactly the four bad chunks
    assert {p.name: p.read_bytes() for p in (out / "chunks").iterdir()} == clean
    status, printed, _ = run_cli(capsys, "cache", "verify", out)
    assert status == 0 and printed.strip() == f"{out}: all 5 chunks OK"
    status, _, err = run_cli(capsys, "cache", "verify")
    assert_one_line_error(status, err, "usage: sdprior cache verify CACHE_DIR")


def test_store_of_another_city_is_refused(tmp_path, pit_store, capsys):
    out = tmp_path / "c"
    status, _, err = run_cli(capsys, "cache", "--sdmap", pit_store, "--dataroot", NUSCENES_ROOT, "--out", out)
    assert_one_line_error(status, err, "boston-seaport", "PIT")
    assert not out.exists()


def test_cli_errors_are_one_line_and_name_flags(tmp_path, boston_store, capsys):
    base = ["cache", "--sdmap", boston_store, "--dataroot", NUSCENES_ROOT]
    cases = [
        (base, "give --out CACHE_DIR"),
        ([*base, "--out", tmp_path / "a", "--workers", "0"], "--workers must be a positive integer"),
        ([*base, "--out", tmp_path / "b", "--chunk-size", "0"], "--chunk-size must be a positive integer"),
        ([*base, "--out", tmp_path / "c", "--res", "-1"], "--res"),
        ([*base, "--out", tmp_path / "d", "--instances"], "HD map"),
        (
            ["cache", "--sdmap", boston_store, "--av2-root", AV2_LOG, "--stride", "0", "--out", tmp_path / "e"],
            "--stride",
        ),
        (["cache", "--sdmap", boston_store, "--out", tmp_path / "f"], "no samples"),
    ]
    for argv, fragment in cases:
        status, _, err = run_cli(capsys, *argv)
        assert_one_line_error(status, err, fragment)
    assert not any(tmp_path.iterdir())
    status, _, err = run_cli(capsys, *base, "--out", tmp_path / "g", "--shard", "2/2")
    assert_one_line_error(status, err, "--shard must be i/n with 0 <= i < n; got 2/2")


def test_not_a_cache(tmp_path, capsys):
    with pytest.raises(CacheError, match="not an sdprior cache"):
        CacheDataset(tmp_path)
    (tmp_path / "stuff.txt").write_text("x")
    status, _, err = run_cli(
        capsys, "cache", "--city", "boston-seaport", "--dataroot", NUSCENES_ROOT, "--out", tmp_path
    )
    assert_one_line_error(status, err, "not an sdprior cache")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stuff.txt"]


def test_av2_root_uses_lidar_sweeps_and_each_logs_own_map(tmp_path, pit_store, capsys):
    """A split root with one log that has sensors/lidar/: one sample per sweep, GT from the log's map."""
    import shutil

    from sdprior.hdmap import load_hdmap
    from sdprior.poses.av2 import AV2Log
    from sdprior.raster.hd import rasterize_hdmap

    root = tmp_path / "av2" / "val"
    log_dir = root / AV2_LOG.name
    shutil.copytree(AV2_LOG, log_dir)
    stamps = AV2Log(log_dir).timestamps[::100][:12] + 7  # sweep times are not pose times
    (log_dir / "sensors" / "lidar").mkdir(parents=True)
    for ts in stamps:
        (log_dir / "sensors" / "lidar" / f"{ts}.feather").write_bytes(b"")
    out = tmp_path / "cache"
    status, printed, _ = run_cli(
        capsys, "cache", "--sdmap", pit_store, "--av2-root", tmp_path / "av2", "--hdmap", "auto", "--out", out
    )
    assert status == 0 and printed.strip() == f"{out}: 12 samples in 1 chunks; shard 0/1: built 1, already done 0"
    ds = CacheDataset(out)
    log = AV2Log(log_dir)
    assert len(ds) == len(stamps) and np.array_equal(ds.poses, log.poses_at(stamps, tolerance_ns=10))
    assert ds[3]["sample_id"] == f"{AV2_LOG.name}_{stamps[3] - 7}" and ds[3]["city"] == "PIT"
    expected = rasterize_hdmap(load_hdmap(log_dir), ds.poses).semantic
    gt = np.stack([ds[i]["gt"] for i in range(len(ds))])
    assert gt.shape == (12, 3, 200, 400) and gt.any() and np.array_equal(gt, expected)
    status, _, _ = run_cli(
        capsys, "cache", "--sdmap", pit_store, "--av2-root", tmp_path / "av2", "--stride", "5", "--out", tmp_path / "s"
    )
    assert status == 0 and np.array_equal(CacheDataset(tmp_path / "s").poses, ds.poses[::5])


def test_nuscenes_cache_with_ground_truth(tmp_path, nuscenes_samples, boston_store, capsys):
    from sdprior.hdmap import load_hdmap
    from sdprior.raster.hd import rasterize_hdmap

    out = tmp_path / "c"
    status, _, _ = run_cli(
        capsys,
        "cache",
        "--sdmap",
        boston_store,
        "--dataroot",
        NUSCENES_ROOT,
        "--hdmap",
        "auto",
        "--out",
        out,
        "--chunk-size",
        "32",
    )
    assert status == 0
    ds = CacheDataset(out)
    assert ds.arrays == ["sd", "gt"]
    expected = rasterize_hdmap(load_hdmap(BOSTON_MAP), nuscenes_samples.poses).semantic
    assert expected.any() and np.array_equal(np.stack([ds[i]["gt"] for i in range(len(ds))]), expected)
    assert set(CacheDataset(out, arrays=["gt"])[0]) == {"gt", "pose", "index", "sample_id", "city"}
    with pytest.raises(CacheError, match="no array depth"):
        CacheDataset(out, arrays=["depth"])


def test_lane_poses_turn_one_av2_log_into_many_patches(tmp_path, pit_store, capsys):
    from sdprior.hdmap import load_hdmap, sample_lane_poses

    out = tmp_path / "lanes"
    options = ["cache", "--sdmap", pit_store, "--lane-poses", "10"]
    status, _, _ = run_cli(capsys, *options, "--hdmap", AV2_LOG, "--out", out, "--range", "60x30", "--res", "0.15")
    assert status == 0
    expected = sample_lane_poses(load_hdmap(AV2_LOG), spacing_m=10, seed=0)
    ds = CacheDataset(out)
    assert len(ds) == len(expected) > 300 and np.array_equal(ds.poses, expected)
    assert ds[0]["gt"].shape == (3, 200, 400) and np.mean([ds[i]["gt"].any() for i in range(0, len(ds), 25)]) == 1.0
    assert ds[5]["sample_id"] == "lane000005" and ds[5]["city"] == "PIT"
    status, _, err = run_cli(capsys, *options, "--out", tmp_path / "x")
    assert_one_line_error(status, err, "--lane-poses", "hdmap")
    status, _, err = run_cli(capsys, *options[:-1], "-5", "--hdmap", AV2_LOG, "--out", tmp_path / "y")
    assert_one_line_error(status, err, "--lane-poses must be a positive number")
    assert_no_leftovers(tmp_path, "x", "y")


def test_pose_file_with_hdmap_auto_is_refused(tmp_path, boston_store, capsys):
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston-seaport\n")
    base = ["cache", "--sdmap", boston_store, "--poses", poses]
    status, _, err = run_cli(capsys, *base, "--hdmap", "auto", "--out", tmp_path / "c")
    assert_one_line_error(status, err, "'auto'", "pose file")
    status, _, _ = run_cli(capsys, *base, "--hdmap", BOSTON_MAP, "--out", tmp_path / "c")
    assert status == 0 and CacheDataset(tmp_path / "c")[0]["gt"].any()


def test_cache_items_collate_without_a_city_and_are_writable(tmp_path, boston_store):
    from sdprior.poses.poseset import PoseSet

    samples = PoseSet(np.array([[1232.8, 969.1, 49.2], [1300.0, 1000.0, -90.0]]))  # no city
    build_cache(tmp_path / "c", samples, {None: boston_store}, CacheConfig.make(chunk_size=1), progress=False)
    ds = CacheDataset(tmp_path / "c")
    item = ds[0]
    assert item["city"] == "" and item["sd"].flags.writeable and item["sd"].any()
    assert ds.store_paths == {"boston-seaport": boston_store.resolve()}
    view = CacheDataset(tmp_path / "c", copy=False)[0]
    assert not view["sd"].flags.writeable and np.array_equal(view["sd"], item["sd"])


def test_malformed_records_and_manifests_are_reported_not_crashed(tmp_path, nuscenes_samples, boston_store):
    out = tmp_path / "c"
    config = CacheConfig.make(chunk_size=32)
    build_cache(out, nuscenes_samples, stores(boston_store), config, progress=False)
    (out / "chunks" / "00001.json").write_text("[1, 2]")
    report = verify_cache(out, progress=False)
    assert [c["chunk"] for c in report["corrupt"]] == [1] and "malformed" in report["corrupt"][0]["problem"]
    with pytest.raises(CacheError, match="incomplete"):
        CacheDataset(out)
    again = build_cache(out, nuscenes_samples, stores(boston_store), config, progress=False)
    assert again["built"] == 1 and verify_cache(out, progress=False)["ok"] == again["chunks"]
    manifest = out / "manifest.json"
    manifest.write_text(json.dumps({"format": "sdprior-cache", "format_version": FORMAT_VERSION}))
    with pytest.raises(CacheError, match="lacks n_chunks"):
        verify_cache(out, progress=False)
    with pytest.raises(CacheError, match="unreadable manifest"):
        build_cache(out, nuscenes_samples, stores(boston_store), config, progress=False)
    manifest.write_text("{")
    with pytest.raises(CacheError, match="unreadable manifest"):
        CacheDataset(out)


def test_out_is_a_file_or_a_directory_another_shard_just_started(tmp_path, nuscenes_samples, boston_store):
    afile = tmp_path / "cache.npy"
    afile.write_bytes(b"x")
    with pytest.raises(CacheError, match="is a file"):
        build_cache(afile, nuscenes_samples, stores(boston_store), progress=False)
    starting = tmp_path / "starting"
    (starting / "chunks").mkdir(parents=True)  # what a shard that started a moment earlier has made so far
    (starting / ".index.parquet.tmp").write_bytes(b"")
    config = CacheConfig.make(chunk_size=32)
    summary = build_cache(starting, nuscenes_samples, stores(boston_store), config, shard=(1, 2), progress=False)
    assert summary["built"] == 1 and (starting / "manifest.json").is_file()
    assert (starting / "chunks" / "00001.json").is_file() and not (starting / "chunks" / "00000.json").exists()


def test_sample_selection_lives_in_the_library(tmp_path):
    from sdprior.cache import AUTO, select_samples
    from sdprior.hdmap.nuscenes import map_expansion_path

    selected = select_samples(dataroot=NUSCENES_ROOT, hdmap=AUTO)
    assert (
        len(selected) == 70 and selected.hd_sources == [str(map_expansion_path(NUSCENES_ROOT, "boston-seaport"))] * 70
    )
    assert select_samples(dataroot=NUSCENES_ROOT).hd_sources is None
    assert select_samples(dataroot=NUSCENES_ROOT, hdmap=BOSTON_MAP).hd_sources == [str(BOSTON_MAP)] * 70
    av2 = select_samples(av2_root=AV2_LOG, stride=50, hdmap=AUTO)
    assert av2.hd_sources == [str(AV2_LOG)] * len(av2) and av2.samples.cities == ["PIT"] * len(av2)
    lanes = select_samples(lane_spacing_m=25, hdmap=AV2_LOG, seed=1)
    assert lanes.hd_sources == [str(AV2_LOG)] * len(lanes) and lanes.samples.sample_ids[0] == "lane000000"
    for kwargs, fragment in (
        ({}, "no samples"),
        ({"dataroot": NUSCENES_ROOT, "av2_root": AV2_LOG}, r"not several \(dataroot, av2_root\)"),
        ({"lane_spacing_m": 5.0}, "lane_spacing_m needs hdmap"),
        ({"lane_spacing_m": 0.0, "hdmap": AV2_LOG}, "lane_spacing_m must be a positive number"),
        ({"av2_root": AV2_LOG, "stride": 0}, "stride must be a positive integer"),
        ({"pose_file": tmp_path / "p.csv", "hdmap": AUTO}, "hdmap 'auto'"),
    ):
        with pytest.raises(ConfigError, match=fragment):
            select_samples(**kwargs)
