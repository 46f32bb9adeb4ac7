"""Cache integrity: verify checks chunks against the manifest; a rerun (or ``verify --repair``) rebuilds
exactly the damaged chunks; one configuration and shared work per directory (locks, real processes);
resource guards; maps that do not cover their samples."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import BOSTON_MAP, NUSCENES_ROOT, REPO, assert_no_leftovers, assert_one_line_error, run_cli

from sdprior.cache import CacheConfig, CacheDataset, build_cache, read_manifest, verify_cache
from sdprior.cache.lock import CacheLock
from sdprior.errors import CacheError, ConfigError

CONFIG = CacheConfig.make(range_m=(60, 30), chunk_size=16, instances=True)


def stores(boston_store):
    return {"boston-seaport": boston_store}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory, nuscenes_samples, boston_store):
    out = tmp_path_factory.mktemp("pristine") / "cache"
    build_cache(out, nuscenes_samples, stores(boston_store), CONFIG, [BOSTON_MAP] * 70, progress=False)
    return out


@pytest.fixture
def cache(tmp_path, pristine):
    out = tmp_path / "cache"
    shutil.copytree(pristine, out)
    return out


def rebuild(out, nuscenes_samples, boston_store, **kwargs):
    return build_cache(out, nuscenes_samples, stores(boston_store), CONFIG, [BOSTON_MAP] * 70, progress=False, **kwargs)


def files(out):
    return {p.name: p.read_bytes() for p in sorted((out / "chunks").iterdir())}


def flip(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def edit_record(chunk, change):
    def damage(out):
        path = out / "chunks" / f"{chunk:05d}.json"
        record = json.loads(path.read_text())
        change(record)
        path.write_text(json.dumps(record))

    return damage


DAMAGE = {
    "byte-flipped": (lambda out: flip(out / "chunks" / "gt-00002.npy"), "gt: sha256 mismatch"),
    "truncated": (
        lambda out: (out / "chunks" / "sd-00001.npy").write_bytes(
            (out / "chunks" / "sd-00001.npy").read_bytes()[:-100]
        ),
        "sd: size",
    ),
    "grown": (
        lambda out: (out / "chunks" / "sd-00001.npy").write_bytes(
            (out / "chunks" / "sd-00001.npy").read_bytes() + b"x"
        ),
        "sd: size",
    ),
    "array-deleted": (lambda out: (out / "chunks" / "instances-00003.npy").unlink(), "instances: array file missing"),
    "record-deleted": (lambda out: (out / "chunks" / "00000.json").unlink(), "completion record missing"),
    "record-garbage": (lambda out: (out / "chunks" / "00004.json").write_text("{"), "malformed completion record"),
    "swapped-with-another-chunk": (
        lambda out: shutil.copyfile(out / "chunks" / "sd-00000.npy", out / "chunks" / "sd-00001.npy"),
        "sd: sha256 mismatch",
    ),
    "record-of-another-configuration": (
        edit_record(2, lambda r: r.update(config_sha256="0" * 64)),
        "built with another configuration",
    ),
    "record-of-another-count": (edit_record(4, lambda r: r.update(count=16)), "record says 16 samples"),
    "record-and-file-of-another-shape": (
        edit_record(1, lambda r: r["arrays"]["gt"].update(shape=[16, 3, 50, 50])),
        "gt: record says raw uint8 [16, 3, 50, 50]",
    ),
}


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_verify_finds_the_damage_and_a_rerun_rebuilds_exactly_that_chunk(
    kind, cache, nuscenes_samples, boston_store, capsys
):
    clean = files(cache)
    damage, fragment = DAMAGE[kind]
    damage(cache)
    status, printed, err = run_cli(capsys, "cache", "verify", cache)
    lines = err.splitlines()
    assert status == 1 and len(lines) == 2, err
    assert fragment in lines[0] and lines[0].startswith(f"sdprior: {cache}: chunk ")
    assert "4 of 5 chunks OK" in lines[1] and "rerun the build command" in lines[1]
    assert json.loads(printed)["ok"] == 4
    summary = rebuild(cache, nuscenes_samples, boston_store)
    assert (summary["built"], summary["skipped"]) == (1, 4)
    assert files(cache) == clean
    assert run_cli(capsys, "cache", "verify", cache)[:2] == (0, f"{cache}: all 5 chunks OK\n")
    assert_no_leftovers(cache)


def test_verify_repair_rebuilds_from_what_the_cache_records(cache, capsys):
    clean = files(cache)
    flip(cache / "chunks" / "sd-00003.npy")
    (cache / "chunks" / "00001.json").unlink()
    status, printed, _ = run_cli(capsys, "cache", "verify", "--repair", cache)
    assert status == 0 and printed.splitlines() == [f"{cache}: rebuilt 2 of 5 chunks", f"{cache}: all 5 chunks OK"]
    for argv in (("verify", "--repair", cache), ("verify", cache, "--repair")):  # either order
        status, printed, err = run_cli(capsys, "cache", *argv)
        assert status == 0 and printed.splitlines()[-1] == f"{cache}: all 5 chunks OK", err
        assert files(cache) == clean
    assert printed.splitlines()[0] == f"{cache}: rebuilt 0 of 5 chunks"


def test_a_missing_or_damaged_index_fails_verify_and_a_rerun_rewrites_it(cache, nuscenes_samples, boston_store, capsys):
    index = cache / "index.parquet"
    for damage, fragment in (
        (lambda: index.unlink(), "index.parquet missing"),
        (lambda: index.write_bytes(b"PAR1 not really"), "index.parquet unreadable"),
    ):
        damage()
        status, _, err = run_cli(capsys, "cache", "verify", cache)
        assert status == 1 and err.splitlines()[0].startswith(f"sdprior: {cache}: {fragment}"), err
        assert "5 of 5 chunks OK, 0 missing, 0 corrupt, " + fragment in err.splitlines()[-1]
        assert rebuild(cache, nuscenes_samples, boston_store)["built"] == 0
        assert run_cli(capsys, "cache", "verify", cache)[0] == 0
    import pyarrow.parquet as pq

    table = pq.read_table(index)
    pq.write_table(table.set_column(3, "x", [np.asarray(table.column("x")) + 1.0]), index)
    status, _, err = run_cli(capsys, "cache", "verify", cache)
    assert status == 1 and "its samples are not those of the manifest" in err


def test_a_manifest_that_disagrees_with_its_configuration_is_damaged(cache, capsys):
    manifest = json.loads((cache / "manifest.json").read_text())
    manifest["arrays"]["sd"]["shape"] = [1, 100, 100]
    (cache / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match=r"its arrays \(sd\) disagree with its configuration"):
        read_manifest(cache)
    status, _, err = run_cli(capsys, "cache", "verify", cache)
    assert_one_line_error(status, err, "the cache is damaged")
    manifest["arrays"]["sd"]["shape"] = [1, 100, 200]
    manifest["n_chunks"] = 4
    (cache / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match="4 chunks cannot hold 70 samples of 16"):
        CacheDataset(cache)


def cli(*argv):
    return [sys.executable, "-m", "cli.sdprior", *[str(a) for a in argv]]


def test_two_builds_of_one_configuration_share_the_work(tmp_path, boston_store, capsys):
    """Two real processes, same command, same directory, started together: both finish, every chunk is
    built once, and the cache equals one built alone."""
    out = tmp_path / "shared"
    command = cli("cache", "--sdmap", boston_store, "--dataroot", NUSCENES_ROOT, "--hdmap", "auto", "--directions")
    command += ["--chunk-size", "1", "--res", "0.15", "--out", str(out)]
    procs = [
        subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in "ab"
    ]
    results = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    built = [int(stdout.split("built ")[1].split(",")[0]) for stdout, _ in results]
    done = [int(stdout.split("already done ")[1]) for stdout, _ in results]
    assert sum(built) == 70 and [b + d for b, d in zip(built, done)] == [70, 70], results
    assert_no_leftovers(out)
    assert_no_leftovers(out / "chunks")
    alone = tmp_path / "alone"
    argv = [*command[3:-1], alone]
    assert run_cli(capsys, *argv)[0] == 0
    a, b = CacheDataset(out), CacheDataset(alone)
    for i in range(0, 70, 7):
        assert all(np.array_equal(a[i][k], b[i][k]) for k in ("sd", "gt", "directions"))
    assert verify_cache(out, progress=False)["ok"] == 70


def test_chunk_locks_keep_writers_apart(tmp_path):
    """A chunk one process holds cannot be taken by another until it lets go; the lock file goes with
    the last writer."""
    root = tmp_path / "c"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from sdprior.cache.lock import CacheLock\n"
            f"lock = CacheLock.acquire({str(root)!r}); lock.release_manifest(); assert lock.try_chunk(3)\n"
            "print('held', flush=True); sys.stdin.readline()\n",
        ],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout is not None and holder.stdin is not None
    assert holder.stdout.readline().strip() == "held"
    lock = CacheLock.acquire(root)
    lock.release_manifest()
    assert lock.locked and not lock.try_chunk(3) and lock.try_chunk(4)
    holder.stdin.write("\n")
    holder.stdin.flush()
    holder.wait(timeout=30)
    lock.wait_chunk(3)  # the holder is gone: free
    (root / "chunks").mkdir()
    (root / "chunks" / ".sd-00003.npy.abc.tmp").write_bytes(b"left by a kill")
    assert lock.close() is True  # last out: cleans up
    assert sorted(p.name for p in root.iterdir()) == ["chunks"] and not any((root / "chunks").iterdir())


def test_a_rerun_after_a_kill_removes_every_temporary(cache, nuscenes_samples, boston_store):
    (cache / ".lock").write_bytes(b"")  # what a killed build leaves
    (cache / ".manifest.json.x1.tmp").write_text("{")
    (cache / ".index.parquet.x2.parquet").write_bytes(b"")
    (cache / "chunks" / ".gt-00002.npy.x3.tmp").write_bytes(b"half")
    (cache / "chunks" / ".00004.json.x4.tmp").write_text("{")
    assert rebuild(cache, nuscenes_samples, boston_store)["built"] == 0
    assert_no_leftovers(cache)
    assert_no_leftovers(cache / "chunks")


def test_disk_estimate_is_checked_against_free_space_before_anything_is_written(
    tmp_path, cache, nuscenes_samples, boston_store, monkeypatch
):
    from sdprior.cache import resources

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(resources.shutil, "disk_usage", lambda path: usage._replace(free=275_000_000))
    with pytest.raises(ConfigError) as excinfo:
        rebuild(tmp_path / "new", nuscenes_samples, boston_store)
    message = str(excinfo.value)
    assert "needs about 14.7 MB of disk (70 samples x 200.0 kB)" in message and "has 275.0 MB free" in message
    assert "max_disk_gb" in message and not (tmp_path / "new").exists()
    assert rebuild(tmp_path / "new", nuscenes_samples, boston_store, max_disk_gb=1)["built"] == 5
    (cache / "chunks" / "sd-00002.npy").unlink()  # a rerun needs room for what is missing only
    assert rebuild(cache, nuscenes_samples, boston_store)["built"] == 1
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="max_disk_gb 1e-06"):
        rebuild(tmp_path / "tiny", nuscenes_samples, boston_store, max_disk_gb=1e-6)
    with pytest.raises(ConfigError, match="plans 70 samples, more than max_samples 69"):
        rebuild(tmp_path / "few", nuscenes_samples, boston_store, max_samples=69)
    assert rebuild(tmp_path / "any", nuscenes_samples, boston_store, max_samples=None)["built"] == 5
    assert not (tmp_path / "tiny").exists() and not (tmp_path / "few").exists()


def test_memory_estimate_scales_with_chunks_and_workers(tmp_path, nuscenes_samples, boston_store, monkeypatch):
    from sdprior.cache import resources

    monkeypatch.setattr(resources, "available_memory", lambda: 20_000_000)
    with pytest.raises(
        ConfigError, match=r"about 30\.7 MB of memory \(2 processes x chunks of 64 samples x 80\.0 kB\), but 20\.0 MB"
    ):
        build_cache(
            tmp_path / "c",
            nuscenes_samples,
            stores(boston_store),
            CacheConfig.make(chunk_size=64),
            workers=2,
            progress=False,
        )
    summary = build_cache(
        tmp_path / "c", nuscenes_samples, stores(boston_store), CacheConfig.make(chunk_size=16), progress=False
    )
    assert summary["built"] == 5


def test_samples_partly_outside_the_hd_map_give_one_warning(tmp_path, boston_store):
    from sdprior.poses.poseset import PoseSet

    poses = PoseSet(
        np.array([[1232.8, 969.1, 49.2], [2500.0, 2000.0, 0.0], [1300.0, 1000.0, -90.0]]),
        ["boston-seaport"] * 3,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        build_cache(
            tmp_path / "c",
            poses,
            stores(boston_store),
            CacheConfig.make(chunk_size=1),
            [BOSTON_MAP] * 3,
            progress=False,
        )
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and messages[0].startswith("1 of 3 samples lie outside the HD map"), messages
    assert "ground truth is empty" in messages[0]
    ds = CacheDataset(tmp_path / "c")
    assert ds[0]["gt"].any() and not ds[1]["gt"].any()


def test_an_hd_map_of_another_city_writes_nothing(tmp_path, capsys):
    from conftest import AV2_LOG

    out = tmp_path / "c"
    status, _, err = run_cli(
        capsys, "cache", "--city", "boston", "--dataroot", NUSCENES_ROOT, "--hdmap", AV2_LOG, "--out", out
    )
    assert_one_line_error(status, err, "samples are in 'boston-seaport'", "HD map", "is of 'PIT'")
    assert not out.exists()


def test_two_builds_of_different_configurations_started_together_one_wins(tmp_path, boston_store):
    """Two real processes into one new directory, seeds 0 and 1: the first to lock it owns it, the other
    fails at once with one line, and the cache is whole and of the winner's configuration."""
    out = tmp_path / "race"
    base = cli("cache", "--sdmap", boston_store, "--dataroot", NUSCENES_ROOT, "--chunk-size", "4", "--out", out)
    procs = [
        subprocess.Popen([*base, "--seed", seed], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for seed in ("0", "1")
    ]
    results = [p.communicate(timeout=180) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], results
    loser = results[[p.returncode for p in procs].index(2)][1]
    assert_one_line_error(2, loser, "holds a cache of another configuration", "config.noise.seed")
    winner_seed = [0, 1][[p.returncode for p in procs].index(0)]
    assert CacheDataset(out).noise.seed == winner_seed
    assert verify_cache(out, progress=False)["ok"] == 18
    assert_no_leftovers(out)


def test_the_dataset_refuses_a_chunk_of_another_configuration(cache):
    edit_record(2, lambda r: r.update(config_sha256="0" * 64))(cache)
    with pytest.raises(CacheError, match="incomplete"):
        CacheDataset(cache)
    assert len(CacheDataset(cache, check_complete=False)) == 70
