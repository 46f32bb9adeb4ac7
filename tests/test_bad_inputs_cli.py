"""Bad inputs of the ``sdprior`` command, table-driven: argparse's own errors for every sub-command, and
the files, numbers, paths, cities and resources of ``rasterize``, ``gt`` and ``align``.

Every case: exit status 2, exactly one stderr line ``sdprior: error: ...`` with the expected fragments,
no traceback, no output file nor hidden temporary left behind, the input files untouched. The kill and
concurrency cases at the end run real ``sdprior`` processes.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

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

TOKEN = "6d9867a65ad3f44a760dd7b0e3bd9c6d"  # first sample of the nuScenes fixture (boston-seaport)
POSE = "1232.8,969.1,49.2"  # a Boston Seaport pose on the fixture's roads


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """Input files of the cases: a PIT store, pose files, a JSON that is no HD map, a text file."""
    from sdprior.osm.extract import extract_store

    folder = tmp_path_factory.mktemp("inputs")
    extract_store(city="PIT", osm=AV2_SD / "PIT.geojson", out=folder / "pit.parquet")
    np.save(folder / "poses.npy", np.array([[1232.8, 969.1, 49.2]]))
    (folder / "pit_poses.csv").write_text("x,y,yaw_deg,city\n1470,211.5,19.2,PIT\n")
    np.save(folder / "huge_yaw.npy", np.array([[1232.8, 969.1, 49.2], [1232.8, 969.1, 1e300]]))
    (folder / "huge_yaw.csv").write_text("x,y,yaw_deg\n1232.8,969.1,49.2\n1232.8,969.1,-2e6\n")
    (folder / "other.json").write_text('{"token": "abc", "scene": []}')
    (folder / "file.txt").write_text("x")
    (folder / "folder.npy").mkdir()
    return folder


def _no_memory(monkeypatch) -> None:
    monkeypatch.setattr("sdprior.atomicio.available_memory_bytes", lambda: 100_000)


def _no_disk(monkeypatch) -> None:
    monkeypatch.setattr("sdprior.atomicio.free_disk_bytes", lambda path: 1000)


def _png_fails(monkeypatch) -> None:
    import cv2

    monkeypatch.setattr(cv2, "imwrite", lambda *a, **k: False)


def _encoding_fails(monkeypatch) -> None:
    import cv2

    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (False, None))


Setup = Callable[[pytest.MonkeyPatch], None] | None

R = ["rasterize", "--sdmap", "{boston}"]  # rasterize with a store: add a pose source
G = ["gt", "--av2-log", str(AV2_LOG)]  # ground truth of the AV2 log: add --timestamp/--all-timestamps
A = ["align", "--sdmap", "{pit}", "--hdmap", str(AV2_LOG)]

# (case id, argv ({out}: the output folder checked for leftovers; {in}: the inputs; {pit}, {boston}:
# stores; {ts}: an AV2 timestamp), fragments of the error line, setup (monkeypatch) or None)
CASES: list[tuple[str, list[str], list[str], Setup]] = [
    # -- argparse's own errors, every sub-command --------------------------------------------------
    ("top-unknown-command", ["rasterise"], ["invalid choice: 'rasterise'", "did you mean 'rasterize'?"], None),
    ("top-unknown-option", ["--verbose"], ["unrecognized arguments: --verbose", "sdprior --help"], None),
    ("extract-no-city", ["extract"], ["the following arguments are required: --city"], None),
    ("extract-margin-not-number", ["extract", "--city", "boston", "--margin", "ten"], ["--margin", "'ten'"], None),
    ("extract-include-no-value", ["extract", "--city", "boston", "--include"], ["--include: expected one"], None),
    ("extract-typo-flag", ["extract", "--city", "boston", "--outt", "x"], ["did you mean --out"], None),
    ("extract-negative-margin-as-option", ["extract", "--city", "b", "--margin", "-5m"], ["write --margin=-5m"], None),
    ("info-no-store", ["info"], ["the following arguments are required: STORE"], None),
    ("info-two-stores", ["info", "a.parquet", "b.parquet"], ["unrecognized arguments: b.parquet"], None),
    ("info-typo-flag", ["info", "a.parquet", "--jsno"], ["did you mean --json"], None),
    ("cities-missing-value", ["cities", "--cities"], ["argument --cities: expected one argument"], None),
    ("cities-stray-argument", ["cities", "boston"], ["unrecognized arguments: boston"], None),
    ("cache-chunk-size-syntax", ["cache", "--chunk-size", "many"], ["--chunk-size: invalid int value"], None),
    ("cache-stride-float", ["cache", "--stride", "1.5"], ["--stride: invalid int value: '1.5'"], None),
    ("cache-workers-float", ["cache", "--workers", "1.5"], ["--workers: invalid int value: '1.5'"], None),
    ("cache-two-sources", ["cache", "--dataroot", "a", "--av2-root", "b"], ["not allowed with argument"], None),
    ("cache-channels-choice", ["cache", "--channels", "skeletn"], ["invalid choice", "'skeleton'?"], None),
    ("cache-action-choice", ["cache", "verfy", "x"], ["invalid choice: 'verfy'", "'verify'?"], None),
    ("eval-no-arrays", ["eval-rasters"], ["required: PRED, GT"], None),
    ("eval-bands-syntax", ["eval-rasters", "p.npy", "g.npy", "--bands", "a,b"], ["--bands", "numbers"], None),
    ("eval-interp-choice", ["eval-rasters", "p.npy", "g.npy", "--interp", "voc"], ["--interp: invalid"], None),
    ("eval-batch-float", ["eval-rasters", "p.npy", "g.npy", "--batch", "1.5"], ["--batch", "'1.5'"], None),
    ("eval-negative-range", ["eval-rasters", "p.npy", "g.npy", "--range", "-60x30"], ["--range=-60x30"], None),
    ("gt-threshold-flag-unknown", ["gt", "--pose", POSE, "--threshold", "1"], ["unrecognized arguments"], None),
    ("lidar-no-out", ["lidar"], ["give --out POINTS.npy"], None),
    ("lidar-sweeps-syntax", ["lidar", "--dataroot", "d", "--token", "t", "--sweeps", "two", "--out", "p.npy"],
     ["--sweeps: invalid int value: 'two'"], None),
    ("lidar-timestamp-syntax", ["lidar", "--av2-log", "x", "--timestamp", "abc", "--out", "p.npy"],
     ["--timestamp 'abc'", "integer number of nanoseconds"], None),
    ("ipm-no-out", ["ipm"], ["give --out BEV.npy"], None),
    ("ipm-range-syntax", ["ipm", "--av2-log", "x", "--timestamp", "5", "--range", "60by30", "--out", "b.npy"],
     ["--range", "LENGTHxWIDTH"], None),
    ("ipm-typo-flag", ["ipm", "--dataroot", "d", "--token", "t", "--outt", "b.npy"], ["did you mean --out"], None),
    ("eval-vectors-no-files", ["eval-vectors"], ["required: PRED.parquet, GT.parquet"], None),
    ("eval-vectors-protocol-choice", ["eval-vectors", "p.parquet", "g.parquet", "--protocol", "mapt"],
     ["invalid choice: 'mapt'", "did you mean 'maptr'?"], None),
    # -- rasterize: numbers and options --------------------------------------------------------------
    ("r-range-syntax", [*R, "--pose", POSE, "--range", "120by60"], ["--range", "LENGTHxWIDTH"], None),
    ("r-range-zero", [*R, "--pose", POSE, "--range", "0x60"], ["--range", "positive"], None),
    ("r-range-pixels", [*R, "--pose", POSE, "--range", "100000x100000", "--res", "0.01"], ["pixels"], None),
    ("r-range-not-whole", [*R, "--pose", POSE, "--range", "100x60", "--res", "0.7"], ["whole number"], None),
    ("r-res-negative", [*R, "--pose", POSE, "--res", "-1"], ["--res"], None),
    ("r-channels-choice", [*R, "--pose", POSE, "--channels", "categories"], ["did you mean 'category'?"], None),
    ("r-seed-float", [*R, "--pose", POSE, "--seed", "1.5"], ["--seed: invalid int value: '1.5'"], None),
    ("r-thickness-float", [*R, "--pose", POSE, "--thickness", "2.5"], ["--thickness: invalid int"], None),
    ("r-thickness-huge", [*R, "--pose", POSE, "--thickness", "100000"], ["thickness"], None),
    ("r-two-thicknesses", [*R, "--pose", POSE, "--thickness", "3", "--thickness-m", "1"], ["not allowed"], None),
    ("r-noise-negative", [*R, "--pose", POSE, "--noise-xy", "-1"], ["--noise-xy"], None),
    ("r-negative-pose", [*R, "--pose", "-5,3,90"], ["--pose: expected one argument", "write --pose=-5,3,90"], None),
    ("r-pose-two-numbers", [*R, "--pose=1,2"], ["--pose '1,2'", "X,Y,YAW"], None),
    ("r-pose-nan", [*R, "--pose", "1,nan,2"], ["three finite numbers"], None),
    ("r-pose-yaw-huge", [*R, "--pose", "1232.8,969.1,1e300", "--out", "{out}/r.npy"],
     ["--pose '1232.8,969.1,1e300'", "yaw 1e+300 degrees is out of range", "1,000,000"], None),
    ("r-pose-yaw-inf", [*R, "--pose", "1232.8,969.1,inf", "--out", "{out}/r.npy"], ["yaw inf is not finite"], None),
    ("r-pose-yaw-nan", [*R, "--pose", "1232.8,969.1,nan", "--out", "{out}/r.npy"], ["yaw nan is not finite"], None),
    ("r-poses-npy-yaw-huge", [*R, "--poses", "{in}/huge_yaw.npy", "--out", "{out}/r.npy"],
     ["huge_yaw.npy: row 1: yaw 1e+300 degrees is out of range"], None),
    ("r-poses-csv-yaw-huge", [*R, "--poses", "{in}/huge_yaw.csv", "--out", "{out}/r.npy"],
     ["huge_yaw.csv line 3: yaw -2000000.0 degrees is out of range"], None),
    ("r-no-pose-source", [*R], ["one of the arguments --pose --poses --dataroot --av2-log is required"], None),
    ("r-two-pose-sources", [*R, "--pose", POSE, "--poses", "{in}/poses.npy"], ["not allowed with"], None),
    ("r-sdmap-and-city", [*R, "--city", "boston", "--pose", POSE], ["--city: not allowed with argument"], None),
    ("r-typo-flag", [*R, "--pose", POSE, "--rnage", "60x30"], ["--rnage", "did you mean --range"], None),
    ("r-token-without-dataroot", [*R, "--pose", POSE, "--token", TOKEN], ["--token needs --dataroot"], None),
    ("r-token-missing-value", [*R, "--dataroot", str(NUSCENES_ROOT), "--token"], ["expected one argument"], None),
    ("r-unknown-token", [*R, "--dataroot", str(NUSCENES_ROOT), "--token", "0123abcd"], ["0123abcd"], None),
    ("r-timestamp-syntax", [*R, "--av2-log", str(AV2_LOG), "--timestamp", "1.5"], ["--timestamp '1.5'"], None),
    # -- rasterize: files and paths ------------------------------------------------------------------
    ("r-store-missing", ["rasterize", "--sdmap", "{out}/none.parquet", "--pose", POSE], ["not found"], None),
    ("r-store-of-other-city", ["rasterize", "--sdmap", "{pit}", "--dataroot", str(NUSCENES_ROOT), "--token", TOKEN],
     ["boston-seaport", "PIT"], None),
    ("r-poses-missing", [*R, "--poses", "{out}/none.csv"], ["pose file not found"], None),
    ("r-poses-extension", [*R, "--poses", "{in}/file.txt"], ["unknown type '.txt'"], None),
    ("r-out-extension", [*R, "--pose", POSE, "--out", "{out}/r.csv"], ["--out is written as .npy", "(not .csv)"], None),
    ("r-png-extension", [*R, "--pose", POSE, "--png", "{out}/r.jpg"], ["--png is written as .png"], None),
    ("r-out-is-png", [*R, "--pose", POSE, "--out", "{out}/a.npy", "--png", "{out}/a.npy"],
     ["--out and --png name the same file"], None),
    ("r-out-is-pose-file", [*R, "--poses", "{in}/poses.npy", "--out", "{in}/poses.npy"],
     ["--out is the input --poses"], None),
    ("r-out-is-directory", [*R, "--pose", POSE, "--out", "{in}/folder.npy"], ["it is a directory"], None),
    ("r-out-under-a-file", [*R, "--pose", POSE, "--out", "{in}/file.txt/r.npy"], ["not writable"], None),
    ("r-png-write-fails", [*R, "--pose", POSE, "--out", "{out}/new/r.npy", "--png", "{out}/new/r.png"],
     ["r.png", "could not encode"], _png_fails),
    # -- rasterize: resources ------------------------------------------------------------------------
    ("r-no-memory", [*R, "--pose", POSE, "--out", "{out}/r.npy"], ["of memory", "--force"], _no_memory),
    ("r-no-disk", [*R, "--pose", POSE, "--out", "{out}/r.npy"], ["of disk", "r.npy 80.1 kB", "--force"], _no_disk),
    # -- gt ------------------------------------------------------------------------------------------
    ("gt-out-is-instances", [*G, "--timestamp", "{ts}", "--out", "{out}/x.npy", "--instances", "{out}/x.npy"],
     ["--out and --instances name the same file"], None),
    ("gt-out-is-png", [*G, "--timestamp", "{ts}", "--out", "{out}/x.npy", "--png", "{out}/x.npy"],
     ["same file"], None),
    ("gt-directions-extension", [*G, "--timestamp", "{ts}", "--directions", "{out}/d.png"],
     ["--directions is written as .npy"], None),
    ("gt-out-is-pose-file", ["gt", "--hdmap", str(BOSTON_MAP), "--poses", "{in}/poses.npy", "--out",
     "{in}/poses.npy"], ["is the input --poses"], None),
    ("gt-hdmap-other-city", ["gt", "--hdmap", str(AV2_LOG), "--dataroot", str(NUSCENES_ROOT), "--token", TOKEN,
     "--out", "{out}/g.npy"], ["PIT", "boston-seaport"], None),
    ("gt-pose-file-other-city", ["gt", "--hdmap", str(BOSTON_MAP), "--poses", "{in}/pit_poses.csv", "--out",
     "{out}/g.npy"], ["samples are in PIT", "'boston-seaport'"], None),
    ("gt-overlay-other-city", [*G, "--timestamp", "{ts}", "--out", "{out}/g.npy", "--png", "{out}/g.png", "--city",
     "boston-seaport"], ["PIT", "boston-seaport"], None),
    ("gt-no-hdmap-for-poses", ["gt", "--pose", POSE], ["give --hdmap SRC"], None),
    ("gt-not-an-hd-map", ["gt", "--hdmap", "{in}/other.json", "--pose", POSE], ["not an HD map"], None),
    ("gt-hdmap-missing", ["gt", "--hdmap", "{out}/none.json", "--pose", POSE], ["HD map not found"], None),
    ("gt-unknown-timestamp", [*G, "--timestamp", "123", "--out", "{out}/g.npy"], ["123"], None),
    ("gt-both-timestamp-kinds", [*G, "--timestamp", "{ts}", "--all-timestamps"], ["not both"], None),
    ("gt-no-disk", [*G, "--timestamp", "{ts}", "--out", "{out}/g.npy", "--instances", "{out}/i.npy"],
     ["of disk", "g.npy 240.1 kB", "i.npy 960.1 kB"], _no_disk),
    ("gt-png-write-fails", [*G, "--timestamp", "{ts}", "--out", "{out}/g.npy", "--instances", "{out}/i.npy",
     "--png", "{out}/g.png"], ["could not encode"], _png_fails),
    # -- align ---------------------------------------------------------------------------------------
    ("a-apply-over-own-store", [*A, "--fit", "rigid", "--apply", "{pit}"], ["--apply is the input --sdmap"], None),
    ("a-apply-extension", [*A, "--fit", "rigid", "--apply", "{out}/x.txt"], ["--apply is written as .parquet"], None),
    ("a-png-extension", [*A, "--png", "{out}/x.jpg"], ["--png is written as .png"], None),
    ("a-apply-is-png", [*A, "--fit", "rigid", "--apply", "{out}/a.png", "--png", "{out}/a.png"],
     ["--apply and --png name the same file"], None),
    ("a-apply-needs-fit", [*A, "--apply", "{out}/x.parquet"], ["--apply needs a fit"], None),
    ("a-fit-choice", [*A, "--fit", "affine"], ["--fit: invalid choice: 'affine'"], None),
    ("a-robust-choice", [*A, "--robust", "hubr"], ["did you mean 'huber'?"], None),
    ("a-spacing-syntax", [*A, "--spacing", "1m"], ["--spacing: invalid float value: '1m'"], None),
    ("a-spacing-zero", [*A, "--spacing", "0"], ["--spacing must be a positive number"], None),
    ("a-spacing-too-fine", [*A, "--spacing", "1e-7"], ["--spacing=1e-07", "of memory", "--force"], None),
    ("a-trim", [*A, "--fit", "rigid", "--trim", "1.5"], ["--trim must be in (0, 1]"], None),
    ("a-missing-hdmap", ["align", "--sdmap", "{pit}"], ["the following arguments are required: --hdmap"], None),
    ("a-cities-differ", ["align", "--sdmap", "{pit}", "--hdmap", str(BOSTON_MAP), "--png", "{out}/a.png"],
     ["'PIT' but the HD map is of 'boston-seaport'"], None),
    ("a-not-an-hd-map", ["align", "--sdmap", "{pit}", "--hdmap", "{in}/other.json"], ["not an HD map"], None),
    ("a-store-missing", ["align", "--sdmap", "{out}/none.parquet", "--hdmap", str(AV2_LOG)], ["not found"], None),
    ("a-store-not-a-store", ["align", "--sdmap", str(AV2_SD / "PIT.geojson"), "--hdmap", str(AV2_LOG)],
     ["PIT.geojson"], None),
    ("a-png-write-fails", [*A, "--fit", "rigid", "--apply", "{out}/al.parquet", "--png", "{out}/al.png"],
     ["cannot encode", "al.png"], _encoding_fails),
]  # fmt: skip


def _av2_timestamp() -> str:
    from sdprior.poses.av2 import AV2Log

    return str(int(AV2Log(AV2_LOG).timestamps[1000]))


def _fill(argv: list[str], values: dict[str, str]) -> list[str]:
    return [re.sub(r"\{(\w+)\}", lambda m: values[m.group(1)], arg) for arg in argv]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.parametrize(("argv", "fragments", "setup"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_leaves_nothing(
    argv, fragments, setup, tmp_path, capsys, monkeypatch, inputs, boston_store
):
    out = tmp_path / "out"
    out.mkdir()
    if setup is not None:
        setup(monkeypatch)
    before = _snapshot(inputs)
    values = {"out": str(out), "in": str(inputs), "pit": str(inputs / "pit.parquet"), "boston": str(boston_store)}
    if any("{ts}" in a for a in argv):
        values["ts"] = _av2_timestamp()
    status, stdout, err = run_cli(capsys, *_fill(argv, values))
    assert_one_line_error(status, err, *fragments)
    assert not stdout.strip(), stdout
    assert not list(out.iterdir()), list(out.iterdir())  # no output, no temporary, no new directory
    assert_no_leftovers(inputs)
    assert _snapshot(inputs) == before


def test_the_table_covers_every_sub_command():
    from cli.sdprior import build_parser

    commands = set(build_parser().sub_parsers())
    covered = {argv[0] for _, argv, _, _ in CASES}
    assert commands <= covered, commands - covered
    assert len(CASES) >= 80


def test_negative_values_in_the_equals_form_work(tmp_path, capsys, boston_store):
    out = tmp_path / "r.npy"
    status, stdout, err = run_cli(capsys, "rasterize", "--sdmap", boston_store, "--pose=-5,3,90", "--out", out)
    assert status == 0, err
    assert np.load(out).shape == (1, 1, 200, 400) and "1 sample(s)" in stdout


def test_force_runs_what_the_guards_refuse(tmp_path, capsys, monkeypatch, boston_store):
    _no_memory(monkeypatch)
    _no_disk(monkeypatch)
    out = tmp_path / "r.npy"
    status, _, err = run_cli(capsys, "rasterize", "--sdmap", boston_store, "--pose", POSE, "--out", out, "--force")
    assert status == 0, err
    assert np.load(out).shape == (1, 1, 200, 400)


# -- real processes: a killed run, two runs at once ------------------------------------------------------


def _sdprior(*argv: object) -> list[str]:
    return [sys.executable, "-m", "cli.sdprior", *(str(a) for a in argv)]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _pose_csv(path: Path, n: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    xy = np.array([1232.8, 969.1]) + rng.uniform(-150, 150, (n, 2))
    yaw = rng.uniform(-180, 180, n)
    path.write_text("x,y,yaw_deg\n" + "".join(f"{x:.3f},{y:.3f},{w:.3f}\n" for (x, y), w in zip(xy, yaw)))
    return path


def test_a_killed_run_leaves_a_temporary_that_the_rerun_removes(tmp_path, capsys, boston_store):
    """SIGKILL a real ``sdprior rasterize`` while it writes; the next run of the same output cleans up."""
    work = tmp_path / "work"
    work.mkdir()
    poses = _pose_csv(tmp_path / "many.csv", 5000)
    out = work / "r.npy"
    process = subprocess.Popen(
        _sdprior("rasterize", "--sdmap", boston_store, "--poses", poses, "--out", out, "--quiet"),
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60

        def writing() -> bool:  # the staged array is open at its full size (not just its npy header)
            for staged in (p / "r.npy" for p in work.iterdir() if p.name.startswith(".r.npy.")):
                with contextlib.suppress(OSError):  # gone or not yet there: look again
                    if staged.stat().st_size > 100_000_000:
                        return True
            return False

        while not writing():
            assert process.poll() is None, process.stderr.read() if process.stderr else ""
            assert time.monotonic() < deadline, "the run never started writing"
            time.sleep(0.01)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(30)
        if process.stderr:
            process.stderr.close()
    assert process.returncode == -signal.SIGKILL
    left = [p for p in work.iterdir()]
    assert not out.exists() and len(left) == 1 and left[0].name.startswith(".r.npy."), left
    assert (left[0] / "r.npy").stat().st_size > 100_000_000  # killed with its 400 MB array open
    status, _, err = run_cli(capsys, "rasterize", "--sdmap", boston_store, "--pose", POSE, "--out", out)
    assert status == 0, err
    assert [p.name for p in work.iterdir()] == ["r.npy"] and np.load(out).shape == (1, 1, 200, 400)


def test_two_runs_writing_one_output_at_once_leave_one_complete_result(tmp_path, capsys, boston_store):
    """Two real processes with different noise seeds write the same --out and --png together: both
    succeed, and the two files are one run's complete result (never a mix), with no temporary left."""
    poses = _pose_csv(tmp_path / "poses.csv", 600)
    work = tmp_path / "work"

    def argv(seed: int, out: Path) -> list[str]:
        return ["rasterize", "--sdmap", str(boston_store), "--poses", str(poses), "--noise-xy", "2", "--seed",
                str(seed), "--out", str(out / "r.npy"), "--png", str(out / "r.png")]  # fmt: skip

    runs = [
        subprocess.Popen(_sdprior(*argv(seed, work)), cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for seed in (1, 2)
    ]  # fmt: skip
    for run in runs:
        _, stderr = run.communicate(timeout=120)
        assert run.returncode == 0 and not stderr.strip(), stderr
    assert sorted(p.name for p in work.iterdir()) == ["r.npy", "r.png"]
    result = _snapshot(work)
    expected = []
    for seed in (1, 2):
        reference = tmp_path / f"seed{seed}"
        assert run_cli(capsys, *argv(seed, reference))[0] == 0
        expected.append(_snapshot(reference))
    assert expected[0]["r.npy"] != expected[1]["r.npy"] and expected[0]["r.png"] != expected[1]["r.png"]
    assert result in expected


def test_flag_names_replace_parameters_but_not_parts_of_paths():
    from cli.sdprior import flag_message

    message = "seed must be an integer; /data/seed/x.npy and seed.npy and my_seed are files; range_m=(1, 2)."
    assert flag_message(message) == (
        "--seed must be an integer; /data/seed/x.npy and seed.npy and my_seed are files; --range=(1, 2)."
    )
    assert flag_message("bad threshold", {"threshold": "--score"}) == "bad --score"


def test_progress_is_off_when_stderr_is_no_terminal_and_with_quiet(tmp_path, capsys, boston_store):
    for extra in ([], ["--quiet"]):
        status, _, err = run_cli(capsys, "rasterize", "--sdmap", boston_store, "--pose", POSE, *extra)
        assert status == 0 and err == ""
