"""Bad inputs of ``sdprior eval-rasters``, table-driven: files that are no rasters, values that are no
masks, scores or instance ids, bad numbers and arguments.

Every case: exit status 2, exactly one stderr line ``sdprior: error: ...`` with the expected fragments,
nothing on stdout (never a 0 % table), no traceback, no hidden temporary left behind and the input files
untouched. The progress-bar cases at the end run real ``sdprior`` processes on a pseudo-terminal.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import BOSTON_MAP, REPO, assert_no_leftovers, assert_one_line_error, run_cli
from metrics_helpers import synthetic_rasters

N, H, W = 3, 100, 200  # 60 x 30 m at 0.3 m/px
FIT = ["--range", "60x30"]


def _ids() -> np.ndarray:
    """Instance ids of three samples: 1-3 lines per class, ids 1.. per class."""
    masks = synthetic_rasters(5, N, shape=(H, W), thickness=3, max_lines=1)
    return masks.astype(np.int32) * np.arange(1, N * 3 + 1, dtype=np.int32).reshape(N, 3, 1, 1)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, boston_store) -> Path:
    """The input files of the cases (one folder, checked unchanged after each case)."""
    import cv2

    folder = tmp_path_factory.mktemp("eval_inputs")
    gt = synthetic_rasters(4, N, shape=(H, W), thickness=3, max_lines=2)
    np.save(folder / "gt.npy", gt)
    scores = gt.astype(np.float32) * 0.8 + 0.1
    np.save(folder / "scores.npy", scores)
    nan = scores.copy()
    nan[1, 2, 5, 5] = np.nan
    np.save(folder / "nan.npy", nan)
    four = np.concatenate([1 - scores.max(axis=1, keepdims=True), scores], axis=1)
    four[2, 0, 0, 0] = np.nan
    np.save(folder / "nan4.npy", four)
    np.save(folder / "logits_nan.npy", np.where(np.isnan(nan), np.nan, 8 * scores - 4).astype(np.float32))
    soft = gt.astype(np.float32)
    soft[0] = cv2.GaussianBlur(soft[0].transpose(1, 2, 0), (5, 5), 1).transpose(2, 0, 1)
    np.save(folder / "soft_gt.npy", soft)
    float_nan = gt.astype(np.float64)
    float_nan[2, 0, 0, 0] = np.nan
    np.save(folder / "nan_gt.npy", float_nan)
    np.save(folder / "minus_gt.npy", gt.astype(np.int16) - (np.arange(N) == 1).reshape(N, 1, 1, 1))
    ids = _ids()
    np.save(folder / "ids.npy", ids)
    negative = ids.copy()
    negative[2][negative[2] == negative[2].max()] = -7
    np.save(folder / "negative_ids.npy", negative)
    np.save(folder / "half_ids.npy", ids.astype(np.float32) / 2)
    np.save(folder / "bool_ids.npy", ids != 0)
    (folder / "table.csv").write_text("sample,divider\n0,1\n")
    (folder / "text.npy").write_text("not an array")
    (folder / "empty.npy").write_bytes(b"")
    (folder / "junk.npy").write_bytes(bytes(range(256)))
    np.save(folder / "objects.npy", np.array([None, 1], dtype=object), allow_pickle=True)
    np.save(folder / "strings.npy", np.array([["a"]]))
    whole = (folder / "gt.npy").read_bytes()
    (folder / "truncated.npy").write_bytes(whole[: len(whole) // 2])
    np.savez(folder / "two.npz", a=gt, b=gt)
    np.savez(folder / "objects.npz", gt=np.array([None], dtype=object))
    (folder / "broken.npz").write_bytes(b"PK\x03\x04 not a zip archive")
    np.save(folder / "flat.npy", np.zeros((N, 100)))
    np.save(folder / "five.npy", np.zeros((N, 5, H, W), np.float32))
    np.save(folder / "gt4.npy", np.zeros((N, 4, H, W), np.uint8))
    np.save(folder / "small.npy", gt[:, :, :50])
    np.save(folder / "two_samples.npy", gt[:2])
    (folder / "not_a_cache").mkdir()
    (folder / "not_a_cache" / "notes.txt").write_text("x")
    poses = folder / "poses.csv"
    poses.write_text("x,y,yaw_deg,city\n1232.8,969.1,49.2,boston-seaport\n1240,975,49.2,boston-seaport\n")
    base = ["cache", "--sdmap", boston_store, "--poses", poses, "--range", "60x30", "--chunk-size", "4"]
    for name, extra in (("sd_cache", []), ("gt_cache", ["--hdmap", BOSTON_MAP])):
        status = subprocess.run(
            [sys.executable, "-m", "cli.sdprior", *map(str, base), "--out", str(folder / name), *map(str, extra)],
            cwd=REPO,
            capture_output=True,
            text=True,
        )
        assert status.returncode == 0, status.stderr
    return folder


# (case id, argv ({in}: the inputs folder), fragments of the error line)
CASES: list[tuple[str, list[str], list[str]]] = [
    # -- files that are no rasters
    ("missing-pred", ["{in}/missing.npy", "{in}/gt.npy"], ["file not found", "missing.npy"]),
    ("missing-gt", ["{in}/gt.npy", "{in}/missing.npy"], ["file not found"]),
    ("csv", ["{in}/table.csv", "{in}/gt.npy", *FIT], ["table.csv is not a .npy array", "text file", "numpy.save"]),
    ("csv-gt", ["{in}/gt.npy", "{in}/table.csv", *FIT], ["table.csv is not a .npy array"]),
    ("text-as-npy", ["{in}/text.npy", "{in}/gt.npy", *FIT], ["text.npy is not a .npy array", "'not an array'"]),
    ("empty-file", ["{in}/empty.npy", "{in}/gt.npy", *FIT], ["not a .npy array", "empty"]),
    ("binary-junk", ["{in}/junk.npy", "{in}/gt.npy", *FIT], ["not a .npy array", "unknown binary format"]),
    ("pickled-objects", ["{in}/objects.npy", "{in}/gt.npy", *FIT], ["objects.npy", "Python objects, not numbers"]),
    ("strings", ["{in}/strings.npy", "{in}/gt.npy", *FIT], ["strings.npy holds <U1 values, not numbers"]),
    ("truncated", ["{in}/truncated.npy", "{in}/gt.npy", *FIT], ["truncated.npy", "truncated"]),
    ("npz-without-the-array", ["{in}/scores.npy", "{in}/two.npz", *FIT], ["no array 'gt'", "(it has a, b)"]),
    (
        "npz-pred-array",
        ["{in}/two.npz", "{in}/gt.npy", *FIT, "--pred-array", "scores"],
        ["no array 'scores'", "(it has a, b)"],
    ),
    ("npz-objects", ["{in}/scores.npy", "{in}/objects.npz", *FIT], ["array 'gt'", "Python objects"]),
    ("npz-broken", ["{in}/broken.npz", "{in}/gt.npy", *FIT], ["broken.npz is not a readable .npz archive"]),
    ("directory-not-a-cache", ["{in}/scores.npy", "{in}/not_a_cache", *FIT], ["not an sdprior cache"]),
    ("cache-without-gt", ["{in}/scores.npy", "{in}/sd_cache", *FIT], ["no array gt", "(it has sd)"]),
    ("cache-without-pred", ["{in}/gt_cache", "{in}/gt.npy", *FIT], ["no array pred", "(it has sd, gt)"]),
    (
        "cache-without-instances",
        ["{in}/ids.npy", "{in}/gt_cache", *FIT, "--gt-instance-ids", "--pred-instance-ids"],
        ["no array instances", "(it has sd, gt)"],
    ),
    ("flat-array", ["{in}/flat.npy", "{in}/gt.npy"], ["(N, C, H, W)"]),
    ("five-channels", ["{in}/five.npy", "{in}/gt.npy", *FIT], ["prediction must have 3 channels"]),
    ("gt-four-channels", ["{in}/scores.npy", "{in}/gt4.npy", *FIT], ["ground truth must have 3 channels"]),
    ("canvas-differs", ["{in}/small.npy", "{in}/gt.npy", *FIT], ["differ in samples or canvas size"]),
    ("samples-differ", ["{in}/two_samples.npy", "{in}/gt.npy", *FIT], ["differ in samples or canvas size"]),
    # -- values that are no scores, masks or instance ids
    ("nan-scores", ["{in}/nan.npy", "{in}/gt.npy", *FIT], ["prediction: NaN scores in sample 1"]),
    ("nan-scores-no-ap", ["{in}/nan.npy", "{in}/gt.npy", *FIT, "--no-ap"], ["NaN scores in sample 1"]),
    ("nan-scores-batch-1", ["{in}/nan.npy", "{in}/gt.npy", *FIT, "--batch", "1"], ["NaN scores in sample 1"]),
    ("nan-four-channels", ["{in}/nan4.npy", "{in}/gt.npy", *FIT], ["NaN scores in sample 2"]),
    ("nan-logits", ["{in}/logits_nan.npy", "{in}/gt.npy", *FIT, "--threshold", "0"], ["NaN scores in sample 1"]),
    (
        "soft-ground-truth",
        ["{in}/scores.npy", "{in}/soft_gt.npy", *FIT],
        ["ground truth must be whole numbers >= 0; sample 0 holds", "soft labels", "swapped?"],
    ),
    ("swapped", ["{in}/gt.npy", "{in}/scores.npy", *FIT], ["ground truth must be whole numbers", "swapped?"]),
    ("nan-ground-truth", ["{in}/scores.npy", "{in}/nan_gt.npy", *FIT], ["sample 2 holds nan"]),
    ("negative-ground-truth", ["{in}/scores.npy", "{in}/minus_gt.npy", *FIT], ["sample 1 holds -1"]),
    (
        "negative-gt-ids",
        ["{in}/ids.npy", "{in}/negative_ids.npy", *FIT, "--gt-instance-ids", "--pred-instance-ids"],
        ["ground truth instance ids must be whole numbers >= 0; sample 2 holds -7"],
    ),
    (
        "negative-pred-ids",
        ["{in}/negative_ids.npy", "{in}/ids.npy", *FIT, "--gt-instance-ids", "--pred-instance-ids"],
        ["prediction instance ids must be whole numbers >= 0; sample 2 holds -7"],
    ),
    (
        "negative-pred-ids-no-ap",
        ["{in}/negative_ids.npy", "{in}/ids.npy", *FIT, "--pred-instance-ids", "--no-ap"],
        ["prediction instance ids", "-7"],
    ),
    (
        "fractional-ids",
        ["{in}/half_ids.npy", "{in}/ids.npy", *FIT, "--gt-instance-ids", "--pred-instance-ids"],
        ["prediction instance ids must be whole numbers >= 0", "holds 0.5"],
    ),
    (
        "bool-ids",
        ["{in}/bool_ids.npy", "{in}/ids.npy", *FIT, "--gt-instance-ids", "--pred-instance-ids"],
        ["prediction instance ids must be integers, not a bool mask"],
    ),
    (
        "ids-four-channels",
        ["{in}/nan4.npy", "{in}/ids.npy", *FIT, "--gt-instance-ids", "--pred-instance-ids"],
        ["prediction instance ids must have 3 channels"],
    ),
    # -- the score threshold
    ("threshold-above-1", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--threshold", "2"], ["--threshold 2", "no pixel"]),
    ("threshold-0-probabilities", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--threshold", "0"], ["every pixel"]),
    ("threshold-negative", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--threshold=-1"], ["outside (0, 1]"]),
    (
        "threshold-nan",
        ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--threshold", "nan"],
        ["--threshold must be a finite number"],
    ),
    (
        "threshold-inf",
        ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--threshold", "inf"],
        ["--threshold must be a finite number"],
    ),
    ("threshold-text", ["{in}/scores.npy", "{in}/gt.npy", "--threshold", "high"], ["--threshold", "invalid float"]),
    # -- patch, bands, thresholds, batch, step
    ("range-text", ["{in}/scores.npy", "{in}/gt.npy", "--range", "1x"], ["argument --range", "120x60"]),
    ("range-zero", ["{in}/scores.npy", "{in}/gt.npy", "--range", "0x30"], ["--range"]),
    ("range-nan", ["{in}/scores.npy", "{in}/gt.npy", "--range", "nanx30"], ["--range"]),
    ("range-does-not-fit", ["{in}/scores.npy", "{in}/gt.npy", "--range", "60x60"], ["covers 60x30 m", "60x60"]),
    ("default-range-does-not-fit", ["{in}/scores.npy", "{in}/gt.npy", "--res", "0.3"], ["120x60"]),
    ("res-zero", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--res", "0"], ["--res must be a positive number"]),
    ("res-nan", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--res", "nan"], ["--res must be a positive number"]),
    ("res-negative", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--res=-0.3"], ["--res must be a positive number"]),
    ("bands-decreasing", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--bands", "10,5"], ["--bands: band edges"]),
    ("bands-one-edge", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--bands", "5"], ["--bands: band edges"]),
    ("bands-nan", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--bands", "nan,3"], ["--bands: band edges"]),
    ("bands-negative", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--bands=-5,3"], ["--bands: band edges"]),
    ("bands-text", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--bands", "near,far"], ["argument --bands"]),
    ("thresholds-zero", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--thresholds", "0,1"], ["--thresholds", "positive"]),
    ("thresholds-nan", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--thresholds", "nan"], ["--thresholds", "positive"]),
    ("thresholds-inf", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--thresholds", "1,inf"], ["--thresholds"]),
    ("thresholds-empty", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--thresholds", ",,"], ["at least one number"]),
    ("thresholds-text", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--thresholds", "1,a"], ["comma-separated"]),
    ("batch-zero", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--batch", "0"], ["--batch must be a positive integer"]),
    ("batch-negative", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--batch=-3"], ["--batch must be a positive"]),
    ("batch-fraction", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--batch", "1.5"], ["--batch", "invalid int"]),
    ("step-zero", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--step", "0"], ["--step must be a positive number"]),
    ("step-nan", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--step", "nan"], ["--step must be a positive number"]),
    ("interp", ["{in}/scores.npy", "{in}/gt.npy", *FIT, "--interp", "10-point"], ["invalid choice", "'10point'"]),
    ("missing-gt-argument", ["{in}/scores.npy"], ["the following arguments are required: GT"]),
    ("misspelt-flag", ["{in}/scores.npy", "{in}/gt.npy", "--quite"], ["did you mean --quiet"]),
]


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


@pytest.mark.parametrize("argv, fragments", [pytest.param(a, f, id=i) for i, a, f in CASES])
def test_bad_input_is_one_line_error(argv, fragments, inputs, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = _snapshot(inputs)
    status, out, err = run_cli(capsys, "eval-rasters", *(a.replace("{in}", str(inputs)) for a in argv))
    assert out == ""  # no table of 0 % (nor any other)
    assert_one_line_error(status, err, *fragments)
    assert _snapshot(inputs) == before
    assert_no_leftovers(tmp_path)
    assert_no_leftovers(inputs)


def test_the_table_has_the_promised_cases():
    assert len(CASES) == len({case for case, _, _ in CASES}) >= 60


# -- progress bar: real processes on a pseudo-terminal ---------------------------------------------------
def _stderr_on_a_terminal(*argv: str) -> tuple[int, str]:
    """Run ``sdprior ARGV`` with stderr on a pseudo-terminal (stdout piped): (status, what stderr showed)."""
    import fcntl
    import pty
    import struct
    import termios

    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 24 rows, 100 columns
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cli.sdprior", *argv],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=follower,
        )
        os.close(follower)
        chunks = []
        while True:
            try:
                data = os.read(leader, 4096)
            except OSError:  # the terminal closed with the process
                break
            if not data:
                break
            chunks.append(data)
        proc.communicate(timeout=120)
    finally:
        os.close(leader)
    return proc.returncode, b"".join(chunks).decode(errors="replace")


def test_progress_bar_on_a_terminal_and_none_with_quiet(inputs):
    argv = ["eval-rasters", str(inputs / "scores.npy"), str(inputs / "gt.npy"), *FIT, "--batch", "1"]
    status, shown = _stderr_on_a_terminal(*argv)
    assert status == 0 and "evaluating" in shown and f"{N}/{N}" in shown, shown
    status, shown = _stderr_on_a_terminal(*argv, "--quiet")
    assert status == 0 and shown == "", shown


def test_no_progress_bar_when_stderr_is_not_a_terminal(inputs, capsys):
    status, out, err = run_cli(capsys, "eval-rasters", inputs / "scores.npy", inputs / "gt.npy", *FIT)
    assert status == 0 and "mAP" in out and err == ""
