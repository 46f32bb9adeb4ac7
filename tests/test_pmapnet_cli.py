"""The ``pmapnet`` command: train / eval / predict / bench, and its one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import (  # noqa: E402
    REPO,
    TINY_RANGE,
    TINY_RES,
    assert_no_leftovers,
    assert_one_line_error,
    run_cli,
    run_pmapnet,
    tiny,
)

from pmapnet.cli import main  # noqa: E402
from pmapnet.config import to_toml  # noqa: E402


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("pmapnet-config") / "tiny.toml"
    path.write_text(to_toml(tiny(**{"optim.lr": 4e-3})))
    return path


@pytest.fixture(scope="module")
def run_dir(caches, tiny_config, tmp_path_factory):
    """A tiny run trained once through the CLI (16 steps on the training cache)."""
    out = tmp_path_factory.mktemp("pmapnet-run") / "run"
    status = main(
        ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", tiny_config]
        + ["--max-steps", "16", "--out", out, "--quiet", "--seed", "1"]
    )
    assert status == 0
    return out


def test_train_prints_a_summary_and_saves_the_run(caches, tiny_config, tmp_path, capsys):
    out = tmp_path / "run"
    status, stdout, err = run_pmapnet(
        capsys, "train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", tiny_config,
        "--epochs", 1, "--fusion", "cnn-concat", "--out", out,
    )  # fmt: skip
    assert status == 0, err
    assert stdout.startswith(f"run {out}: 4 steps, 1 complete epochs, val mIoU ")
    assert "epoch 1: step 4" in err  # the epoch line (no progress bar: stderr is not a terminal)
    saved = (out / "config.toml").read_text()
    assert 'fusion = "cnn-concat"' in saved and "epochs = 1" in saved and "max_steps = 0" in saved
    run_info = json.loads((out / "run.json").read_text())
    assert run_info["world_size"] == 1 and run_info["inputs"]["train_cache"]["samples"] == 16
    # resume a finished run with a larger budget: one more epoch
    status, stdout, err = run_pmapnet(
        capsys, "train", "--train-cache", caches.train, "--val-cache", caches.val, "--out", out,
        "--resume", "--epochs", 2, "--quiet",
    )  # fmt: skip
    assert status == 0, err
    assert "8 steps, 2 complete epochs" in stdout and err == ""


def _train_args(caches, tiny_config, out):
    return ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", tiny_config, "--out", out]


@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        ({"--train-cache": "nogt"}, ["has no ground truth ('gt')", "--hdmap"]),
        ({"--val-cache": "grid2"}, ["differ in grid: 24x12 m @ 0.3 m", "48x24 m"]),
        ({"--val-cache": "cat4"}, ["differ in SD channels: 1", "vs 4"]),
        ({"--val-cache": "missing"}, ["validation cache not found"]),
        ({"--batch-size": "0"}, ["train: argument --batch-size: must be at least 1; got 0"]),
        ({"--max-steps": "x"}, ["argument --max-steps: expected an integer; got 'x'"]),
        ({"--batch-size": "32"}, ["16 samples, fewer than one batch of 32"]),
        (
            {"--fusion": "sum"},
            ["--fusion", "unknown value 'sum'; use one of: none, concat, cnn-concat, cross-attn, or module:Class"],
        ),
        ({"--sd-noise-xy": "-1"}, ["argument --sd-noise-xy: must be a number >= 0"]),
        ({"--epochs": "2", "--max-steps": "3"}, ["not allowed with argument"]),
        ({"--config": "unknown-key"}, ["unknown config key train.bacth_size"]),
        ({"--config": "bad-toml"}, ["is not valid TOML"]),
        ({"--config": "missing"}, ["config file not found"]),
        ({"--resume": None}, ["nothing to resume", "does not exist"]),
    ],
)
def test_train_refusals(caches, tiny_config, tmp_path, capsys, change, fragments):
    """Each bad input: exit 2, one line 'pmapnet: error: ...', no run directory left behind."""
    (tmp_path / "unknown-key.toml").write_text("[train]\nbacth_size = 4\n")
    (tmp_path / "bad-toml.toml").write_text("[train\n")
    out = tmp_path / "run"
    argv = _train_args(caches, tiny_config, out)
    for flag, value in change.items():
        if flag in ("--train-cache", "--val-cache"):
            value = getattr(caches, value, tmp_path / value)
        elif flag == "--config":
            value = tmp_path / f"{value}.toml"
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag] if value is None else [flag, value]
    status, _, err = run_pmapnet(capsys, *argv)
    assert_one_line_error(status, err, *fragments, prog="pmapnet")
    assert not out.exists()
    assert_no_leftovers(tmp_path, "run")


def test_train_refuses_an_existing_run(caches, tiny_config, run_dir, capsys):
    before = sorted(p.name for p in run_dir.iterdir())
    status, _, err = run_pmapnet(capsys, *_train_args(caches, tiny_config, run_dir))
    assert_one_line_error(status, err, "holds a run; resume it, or choose another output directory", prog="pmapnet")
    status, _, err = run_pmapnet(
        capsys, "train", "--train-cache", caches.train, "--val-cache", caches.val, "--out", run_dir, "--resume",
        "--bev", "sd-only",
    )  # fmt: skip
    assert_one_line_error(status, err, "was trained with", "--bev", "= 'observed' (asked: 'sd-only')", prog="pmapnet")
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_no_command_and_interrupt(capsys, monkeypatch, caches, tiny_config, tmp_path):
    status, _, err = run_pmapnet(capsys)
    assert status == 2 and "usage: pmapnet" in err
    status, _, err = run_pmapnet(capsys, "frobnicate")
    assert_one_line_error(status, err, "invalid choice: 'frobnicate'", prog="pmapnet")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("pmapnet.engine.fit.fit", interrupted)
    status, _, err = run_pmapnet(capsys, *_train_args(caches, tiny_config, tmp_path / "run"))
    assert status == 130 and err.strip() == "pmapnet: interrupted"


def test_eval_equals_sdprior_eval_rasters_on_the_predictions(run_dir, caches, tmp_path, capsys):
    """predict -> pred.npy -> 'sdprior eval-rasters pred.npy CACHE --json' == 'pmapnet eval --json' minus fps."""
    status, stdout, err = run_pmapnet(
        capsys, "predict", "--run", run_dir, "--cache", caches.val, "--out", tmp_path / "p"
    )
    assert status == 0, err
    assert "(8x4x40x80) float16 probabilities" in stdout
    grid = ["--range", TINY_RANGE, "--res", TINY_RES]
    status, stdout, err = run_cli(capsys, "eval-rasters", tmp_path / "p" / "pred.npy", caches.val, "--json", *grid)
    assert status == 0, err
    expected = json.loads(stdout)
    status, stdout, err = run_pmapnet(
        capsys, "eval", "--run", run_dir, "--cache", caches.val, "--json", "--fps-runs", 3
    )
    assert status == 0, err
    got = json.loads(stdout)
    assert got.pop("sd_mode") == "cached"
    fps = got.pop("fps")
    assert isinstance(fps, float) and fps > 0
    assert got == expected
    assert expected["miou"] > 0 and set(expected["ap"]) == {"divider", "ped_crossing", "boundary"}


def test_eval_prior_reliance_modes(run_dir, caches, capsys):
    results = {}
    for extra in ([], ["--sd", "none"], ["--shift-m", "0,3", "--shift-yaw", "5"]):
        status, stdout, err = run_pmapnet(
            capsys, "eval", "--run", run_dir, "--cache", caches.val, "--json", "--fps-runs", 0, "--no-ap", *extra
        )
        assert status == 0, err
        result = json.loads(stdout)
        assert result["fps"] is None and result["ap"] is None
        results[result["sd_mode"]] = result
    assert set(results) == {"cached", "none", "shifted"}
    assert results["shifted"]["sd_shift"] == {"dx_m": 0.0, "dy_m": 3.0, "dyaw_deg": 5.0}
    assert results["none"]["iou"] != results["cached"]["iou"]  # the model reads its SD input
    assert results["shifted"]["iou"] != results["cached"]["iou"]
    status, stdout, err = run_pmapnet(capsys, "eval", "--run", run_dir, "--cache", caches.val, "--fps-runs", 0)
    assert status == 0 and "IoU (%)" in stdout and "mAP:" in stdout and "SD input: cached" in stdout


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--sd", "shifted"], "--sd 'shifted' needs a shift (dx m, dy m, dyaw deg), not (0, 0, 0)"),
        (
            ["--sd", "none", "--shift-m", "1,0"],
            "--shift-m/--shift-yaw (1.0, 0.0, 0.0) is given but the SD input is 'none'",
        ),
        (["--shift-m", "1"], "expected DX,DY"),
        (["--cache", "grid2"], "was trained on 24x12 m"),
        (["--cache", "cat4"], "has 4 SD channels"),
        (["--cache", "nogt"], "no ground truth"),
        (["--run", "nowhere"], "run directory not found"),
        (["--run", "cache"], "is not a pmapnet run"),
    ],
)
def test_eval_refusals(run_dir, caches, tmp_path, capsys, argv, fragment):
    args = {"--run": str(run_dir), "--cache": str(caches.val)}
    rest = []
    it = iter(argv)
    for flag in it:
        if flag in args:
            value = next(it)
            args[flag] = {"nowhere": str(tmp_path / "nowhere"), "cache": str(caches.val)}.get(
                value, str(getattr(caches, value, value))
            )
        else:
            rest.append(flag)
    status, _, err = run_pmapnet(capsys, "eval", *[v for kv in args.items() for v in kv], *rest, "--fps-runs", 0)
    assert_one_line_error(status, err, fragment, prog="pmapnet")


def test_predict_writes_what_it_says(run_dir, caches, tmp_path, capsys):
    out = tmp_path / "pred"
    status, _, err = run_pmapnet(capsys, "predict", "--run", run_dir, "--cache", caches.nogt, "--out", out)
    assert_one_line_error(
        status,
        err,
        "no ground truth ('gt'; the observed BEV source reads it (a simulation from the ground truth))",
        prog="pmapnet",
    )
    status, _, err = run_pmapnet(
        capsys, "predict", "--run", run_dir, "--cache", caches.val, "--out", out, "--png", "--png-limit", 3
    )
    assert status == 0, err
    pred = np.load(out / "pred.npy")
    assert pred.shape == (8, 4, 40, 80) and pred.dtype == np.float16
    assert np.allclose(pred.astype(np.float32).sum(axis=1), 1.0, atol=2e-3)  # soft-max probabilities
    info = json.loads((out / "predict.json").read_text())
    assert info["pred"]["channels"] == ["background", "divider", "ped_crossing", "boundary"]
    from sdprior.cache import CacheDataset

    assert info["sample_ids"] == CacheDataset(caches.val).sample_ids and info["png"] == 3
    assert sorted(p.name for p in (out / "png").iterdir()) == ["00000.png", "00001.png", "00002.png"]
    import cv2

    picture = cv2.imread(str(out / "png" / "00001.png"))
    assert picture is not None and picture.shape[1] > 4 * 80  # four panels side by side
    assert_no_leftovers(out)
    # the rows are the samples in cache order: sample 5 alone gives row 5
    from pmapnet.evaluate import eval_dataset, load_run

    run = load_run(run_dir, "cpu")
    dataset = eval_dataset(run, caches.val)
    with torch.no_grad():
        logits = run.model({k: v[None] for k, v in dataset[5].items()})["seg"]
    row = np.load(out / "pred.npy")[5].astype(np.float32)
    assert np.allclose(row, torch.softmax(logits, 1)[0].numpy(), atol=1e-3)
    status, _, err = run_pmapnet(capsys, "predict", "--run", run_dir, "--cache", caches.val, "--out", out / "pred.npy")
    assert_one_line_error(status, err, "is a file", prog="pmapnet")


def test_bench_json(tiny_config, capsys):
    status, stdout, err = run_pmapnet(
        capsys, "bench", "--config", tiny_config, "--range", "24x12", "--res", "0.3", "--repeats", 2, "--threads", 1,
        "--json",
    )  # fmt: skip
    assert status == 0, err
    result = json.loads(stdout)
    assert {"ms_per_forward", "params", "train_step_ms", "peak_mem_mb"} <= set(result)
    assert result["ms_per_forward"] > 0 and result["params"] > 0
    status, _, err = run_pmapnet(capsys, "bench", "--range", "24x12", "--res", "0.7", "--repeats", 1)
    assert_one_line_error(status, err, "--range", prog="pmapnet")


def test_python_m_pmapnet():
    done = subprocess.run(
        [sys.executable, "-m", "pmapnet", "--version"], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert done.returncode == 0 and done.stdout.startswith("pmapnet ")
