"""Atomic outputs: complete file or untouched target, ordinary permissions, clear errors."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from sdprior.atomicio import atomic_path, check_writable, save_npy_atomic, write_bytes_atomic
from sdprior.errors import OutputError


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
