"""Atomic outputs: complete file or untouched target, ordinary permissions, clear errors."""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sdprior.atomicio import (
    AtomicOutputs,
    atomic_path,
    check_disk,
    check_memory,
    check_outputs,
    check_writable,
    close_npy,
    format_bytes,
    npy_bytes,
    open_npy,
    remove_stale_outputs,
    same_file,
    save_npy_atomic,
    write_bytes_atomic,
)
from sdprior.errors import ConfigError, OutputError


def test_failure_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("job died")
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.bin"]


def test_outputs_get_umask_permissions(tmp_path):
    write_bytes_atomic(tmp_path / "a.bin", b"x")
    mode = stat.S_IMODE((tmp_path / "a.bin").stat().st_mode)
    mask = os.umask(0)
    os.umask(mask)
    assert mode == 0o666 & ~mask


def test_npy_round_trip_and_mmap(tmp_path):
    array = np.arange(24, dtype=np.uint8).reshape(2, 3, 4)
    save_npy_atomic(tmp_path / "sub" / "a.npy", array)
    assert np.array_equal(np.load(tmp_path / "sub" / "a.npy", mmap_mode="r"), array)


def test_check_writable(tmp_path):
    check_writable(tmp_path / "new" / "deeper" / "x.npy")
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not writable"):
        check_writable(tmp_path / "file" / "x.npy")
    with pytest.raises(OutputError, match="directory"):
        check_writable(tmp_path)


# -- several outputs of one job -------------------------------------------------------------------------


def test_outputs_are_written_together(tmp_path):
    a, b = tmp_path / "a.npy", tmp_path / "sub" / "b.bin"
    with AtomicOutputs([a, None, b]) as staged:
        np.save(staged[a], np.arange(3))
        staged[b].write_bytes(b"new")
        assert not a.exists() and not b.exists()  # nothing is in place before the end of the block
        assert staged[a].name == "a.npy" and staged[a].parent.name.startswith(".a.npy.")
    assert np.array_equal(np.load(a), np.arange(3)) and b.read_bytes() == b"new"
    assert sorted(os.listdir(tmp_path)) == ["a.npy", "sub"] and os.listdir(tmp_path / "sub") == ["b.bin"]


def test_a_failure_writes_none_and_keeps_the_old_files(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "new" / "deeper" / "b.bin"
    a.write_bytes(b"old")
    with pytest.raises(RuntimeError), AtomicOutputs([a, b]) as staged:
        staged[a].write_bytes(b"half")
        raise RuntimeError("the second output failed")
    assert a.read_bytes() == b"old" and os.listdir(tmp_path) == ["a.bin"]  # the new directories are gone too


def test_an_output_never_written_fails_the_job(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    with pytest.raises(OutputError, match="nothing was written"), AtomicOutputs([a, b]) as staged:
        staged[a].write_bytes(b"x")
    assert os.listdir(tmp_path) == []


def test_a_failed_rename_restores_the_outputs_already_replaced(tmp_path, monkeypatch):
    a, b, c = tmp_path / "a.bin", tmp_path / "b.bin", tmp_path / "c.bin"
    a.write_bytes(b"old a")
    real_replace = os.replace

    def replace(src, dst):
        if str(dst) == str(c):
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OutputError, match="cannot write .*c.bin: No space left"), AtomicOutputs([a, b, c]) as staged:
        for target in (a, b, c):
            staged[target].write_bytes(b"new")
    assert a.read_bytes() == b"old a" and sorted(os.listdir(tmp_path)) == ["a.bin"]


def test_stale_staging_directories_are_removed_and_live_ones_kept(tmp_path):
    target = tmp_path / "r.npy"
    holder = subprocess.Popen(  # a live run of another process holds its staging directory
        [sys.executable, "-c", HOLD, str(target)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None
        live = Path(holder.stdout.readline().strip())
        assert live.is_dir()
        stale = tmp_path / ".r.npy.dead1234.partial"  # a killed run's: its lock file is not locked
        stale.mkdir()
        (stale / ".lock").write_bytes(b"")
        (stale / "r.npy").write_bytes(b"half")
        other = tmp_path / ".other.npy.dead.partial"  # another target's: not ours to remove
        other.mkdir()
        assert remove_stale_outputs([target]) == [stale]
        assert live.is_dir() and other.is_dir() and not stale.exists()
    finally:
        holder.kill()
        holder.wait()
    assert remove_stale_outputs([target]) == [live]  # the holder is dead now: its directory is stale


HOLD = """
import sys, time
from sdprior.atomicio import AtomicOutputs
with AtomicOutputs([sys.argv[1]]) as staged:
    print(staged[sys.argv[1]].parent, flush=True)
    time.sleep(60)
"""


def test_a_killed_process_leaves_a_directory_the_next_run_removes(tmp_path):
    target = tmp_path / "r.npy"
    code = (
        "import os, signal, sys\nfrom sdprior.atomicio import AtomicOutputs\n"
        "with AtomicOutputs([sys.argv[1]]) as staged:\n"
        "    staged[sys.argv[1]].write_bytes(b'half')\n    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    done = subprocess.run([sys.executable, "-c", code, str(target)])
    assert done.returncode == -9 and len(os.listdir(tmp_path)) == 1
    with AtomicOutputs([target]) as staged:
        staged[target].write_bytes(b"done")
    assert os.listdir(tmp_path) == ["r.npy"] and target.read_bytes() == b"done"


def test_check_outputs(tmp_path):
    source = tmp_path / "poses.npy"
    source.write_bytes(b"x")
    ok = check_outputs({"--out": (tmp_path / "r.npy", (".npy",)), "--png": (None, (".png",))}, {"--poses": source})
    assert ok == {"--out": tmp_path / "r.npy"}
    cases = [
        ({"--out": (tmp_path / "a.npy", (".npy",)), "--png": (tmp_path / "a.npy", (".png",))}, "name the same file"),
        ({"--out": (source, (".npy",))}, "--out is the input --poses"),
        ({"--out": (tmp_path / "link.npy", (".npy",))}, "--out is the input --poses"),
        ({"--png": (tmp_path / "x.jpg", (".png",))}, "--png is written as .png; give a name ending in .png (not .jpg)"),
        ({"--out": (tmp_path, ("",))}, "it is a directory"),
    ]
    (tmp_path / "link.npy").symlink_to(source)
    for outputs, message in cases:
        with pytest.raises(OutputError, match=re.escape(message)):
            check_outputs(outputs, {"--poses": source})


def test_same_file():
    assert same_file("a/../b.npy", "b.npy") and not same_file("a.npy", "b.npy")


def test_npy_memory_maps(tmp_path):
    array = open_npy(tmp_path / "a.npy", (3, 2, 4), np.int32)
    array[1] = 7
    close_npy(tmp_path / "a.npy", array)
    del array
    loaded = np.load(tmp_path / "a.npy")
    assert loaded.dtype == np.int32 and loaded.shape == (3, 2, 4) and loaded[1].min() == 7 and loaded[0].max() == 0
    assert (tmp_path / "a.npy").stat().st_size == npy_bytes((3, 2, 4), np.int32)
    empty = open_npy(tmp_path / "e.npy", (0, 3), np.uint8)
    close_npy(tmp_path / "e.npy", empty)
    assert np.load(tmp_path / "e.npy").shape == (0, 3)


def test_resource_checks(tmp_path, monkeypatch):
    monkeypatch.setattr("sdprior.atomicio.available_memory_bytes", lambda: 2_000_000_000)
    check_memory(1_000_000_000, "the job", "use less")
    with pytest.raises(
        ConfigError, match=r"^the job needs about 3.0 GB of memory but about 2.0 GB is available; use less$"
    ):
        check_memory(3e9, "the job", "use less")
    check_disk({tmp_path / "a.npy": 1000}, "free some")
    monkeypatch.setattr("sdprior.atomicio.free_disk_bytes", lambda path: 1500)
    with pytest.raises(OutputError, match=r"need about 2.0 kB of disk \(.*a.npy 1.0 kB, .*b.npy 1.0 kB\) but 1.5 kB"):
        check_disk({tmp_path / "a.npy": 1000, tmp_path / "new" / "b.npy": 1000}, "free some")
    assert format_bytes(999) == "999 B" and format_bytes(7.2e9) == "7.2 GB"


def test_commits_into_one_directory_take_turns(tmp_path):
    """A job commits only while no other holds the directory: the files one job leaves are all its own."""
    code = (
        "import fcntl, os, sys, time\nfd = os.open(sys.argv[1], os.O_RDONLY)\nfcntl.flock(fd, fcntl.LOCK_EX)\n"
        "print('locked', flush=True)\ntime.sleep(0.8)\n"
    )
    other = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert other.stdout is not None and other.stdout.readline().strip() == "locked"
    started = time.monotonic()
    with AtomicOutputs([tmp_path / "a.bin"]) as staged:
        staged[tmp_path / "a.bin"].write_bytes(b"x")
    assert time.monotonic() - started > 0.3  # it waited for the other commit
    other.wait()
