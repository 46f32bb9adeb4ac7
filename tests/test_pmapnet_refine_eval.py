"""pmapnet eval / predict / bench on the HD prior's runs: refine runs (S and S+H), MAE pre-training runs.

The runs are tiny and built once per module: an SD run trained through the CLI (16 steps), then a
refine run whose SD model carries the SD run's weights and whose MAE head is freshly initialised
(seeded), and an MAE pre-training run (fresh MAE, grid masking), both written with the run directory's
public writers (config.toml, run.json with its kind, checkpoint.pt), as ``pmapnet train`` writes them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import (  # noqa: E402
    TINY_RANGE,
    TINY_RES,
    assert_no_leftovers,
    assert_one_line_error,
    run_cli,
    run_pmapnet,
    tiny,
)

from pmapnet.cli import main  # noqa: E402
from pmapnet.config import MAE_TINY, RunConfig, read_toml, to_toml  # noqa: E402
from pmapnet.runs.checkpoint import TrainState, checkpoint_payload, read_checkpoint, write_checkpoint  # noqa: E402
from pmapnet.runs.kinds import KINDS  # noqa: E402
from pmapnet.runs.layout import CHECKPOINT, write_run_config, write_run_info  # noqa: E402

#: keys every eval object has (the sdprior eval-rasters object plus fps)
EVAL_KEYS = {"iou", "miou", "iou_by_band", "ap", "map", "fps", "samples", "config", "sd_mode"}


def write_run(out: Path, cfg: RunConfig, model: torch.nn.Module, kind: str, step: int = 0) -> Path:
    """A run directory as ``pmapnet train`` leaves it (the files eval / predict read); weights only."""
    out.mkdir(parents=True)
    write_run_config(out, cfg, kind, KINDS[kind].sections)
    write_run_info(out, kind, {}, 1, cfg.train.batch_size, {})
    write_checkpoint(out / CHECKPOINT, checkpoint_payload(model, kind, cfg, TrainState(step=step)))
    return out


@pytest.fixture(scope="module")
def sd_run(caches, tmp_path_factory):
    """A tiny SD run trained through the CLI (16 steps)."""
    root = tmp_path_factory.mktemp("refine-eval")
    config = root / "tiny.toml"
    config.write_text(to_toml(tiny(**{"optim.lr": 4e-3})))
    out = root / "sd"
    status = main(
        ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config]
        + ["--max-steps", "16", "--out", out, "--quiet", "--seed", "1"]
    )
    assert status == 0
    return out


@pytest.fixture(scope="module")
def refine_run(sd_run, tmp_path_factory):
    """A refine run: the SD run's SD model + a fresh seeded MAE head (MAE_TINY)."""
    sd_cfg = RunConfig.from_dict(read_toml(sd_run / "config.toml"))
    cfg = dataclasses.replace(sd_cfg.override({"refine.mae_run": "hand-built"}), mae=MAE_TINY)
    payload = read_checkpoint(sd_run / "checkpoint.pt")
    from sdprior.grid import EgoGrid

    torch.manual_seed(3)
    model = KINDS["refine"].build(cfg, EgoGrid.from_dict(payload["grid"]))
    model.sd_model.load_state_dict(payload["model"])
    return write_run(tmp_path_factory.mktemp("refine-eval") / "refine", cfg, model, "refine", step=7)


@pytest.fixture(scope="module")
def pretrain_run(sd_run, tmp_path_factory):
    """An MAE pre-training run (fresh seeded MAE_TINY, checkerboard masking of a 10 x 10 grid)."""
    from sdprior.grid import EgoGrid

    mae = MAE_TINY.replace(mask={"mode": "grid", "grid_count": 10})
    cfg = RunConfig(mae=mae).override({"train.threads": 1, "train.device": "cpu"})
    grid = EgoGrid.from_dict(read_checkpoint(sd_run / "checkpoint.pt")["grid"])
    torch.manual_seed(4)
    model = KINDS["mae-pretrain"].build(cfg, grid)
    return write_run(tmp_path_factory.mktemp("refine-eval") / "pretrain", cfg, model, "mae-pretrain")


def eval_json(capsys, run, cache, *extra):
    status, stdout, err = run_pmapnet(capsys, "eval", "--run", run, "--cache", cache, "--json", *extra)
    assert status == 0, err
    return json.loads(stdout)


def without(result: dict, *keys: str) -> dict:
    return {k: v for k, v in result.items() if k not in keys}


# -- eval ---------------------------------------------------------------------------------------------


def test_refine_eval_reports_S_and_SH_and_S_is_the_sd_model(refine_run, sd_run, caches, capsys):
    got = eval_json(capsys, refine_run, caches.val, "--fps-runs", 2)
    assert set(got) == {"S", "S+H"}
    for name in ("S", "S+H"):
        assert set(got[name]) >= EVAL_KEYS, name
        assert isinstance(got[name]["fps"], float) and got[name]["fps"] > 0
        assert got[name]["sd_mode"] == "cached" and got[name]["samples"] == 8
        assert set(got[name]["ap"]) == {"divider", "ped_crossing", "boundary"}
    # S: the SD branch alone, exactly what the SD-only run with the same weights scores
    sd_only = eval_json(capsys, sd_run, caches.val, "--fps-runs", 0)
    assert without(got["S"], "fps") == without(sd_only, "fps")
    assert got["S"]["miou"] > 0
    assert got["S+H"]["iou"] != got["S"]["iou"]  # the (untrained) head changes the prediction


def test_refine_eval_text_and_prior_reliance(refine_run, caches, capsys):
    status, stdout, err = run_pmapnet(capsys, "eval", "--run", refine_run, "--cache", caches.val, "--fps-runs", 1)
    assert status == 0, err
    assert "S = SD branch alone, S+H = refined by the HD prior" in stdout
    assert "IoU (%) S / S+H" in stdout and "AP (%) S / S+H" in stdout and "mAP: S " in stdout
    assert "forward: S " in stdout and "FPS, S+H " in stdout
    cached = eval_json(capsys, refine_run, caches.val, "--fps-runs", 0, "--no-ap")
    none = eval_json(capsys, refine_run, caches.val, "--fps-runs", 0, "--no-ap", "--sd", "none")
    shifted = eval_json(
        capsys, refine_run, caches.val, "--fps-runs", 0, "--no-ap", "--shift-m", "0,3", "--shift-yaw", "5"
    )
    for name in ("S", "S+H"):
        assert none[name]["sd_mode"] == "none" and shifted[name]["sd_mode"] == "shifted"
        assert shifted[name]["sd_shift"] == {"dx_m": 0.0, "dy_m": 3.0, "dyaw_deg": 5.0}
        assert none[name]["fps"] is None and none[name]["ap"] is None
    assert none["S"]["iou"] != cached["S"]["iou"] and shifted["S"]["iou"] != cached["S"]["iou"]


def test_refine_eval_realism_passes_through(refine_run, caches, capsys):
    got = eval_json(capsys, refine_run, caches.val, "--fps-runs", 0, "--no-ap", "--realism")
    assert "realism" in got["S"] and "realism" in got["S+H"]
    assert set(got["S"]["realism"]) >= {"length_ratio", "fragments_per_100m", "by_band"}
    plain = eval_json(capsys, refine_run, caches.val, "--fps-runs", 0, "--no-ap")
    assert "realism" not in plain["S"]
    status, stdout, err = run_pmapnet(
        capsys, "eval", "--run", refine_run, "--cache", caches.val, "--fps-runs", 0, "--no-ap", "--realism"
    )
    assert status == 0, err
    assert "length pred/GT" in stdout and "fragments/100m" in stdout and "realism S / S+H" in stdout


def test_pretrain_eval_scores_the_reconstruction_of_masked_gt(pretrain_run, caches, capsys):
    got = eval_json(capsys, pretrain_run, caches.val, "--fps-runs", 1)
    assert set(got) >= EVAL_KEYS and got["kind"] == "mae-pretrain" and got["fps"] > 0
    assert got["mask"]["mode"] == "grid" and got["mask"]["grid_count"] == 10
    # checkerboard of a 10 x 10 grid on 40 x 80 px: exactly half of every class channel is masked
    assert got["masked_area"]["fraction"] == {"divider": 0.5, "ped_crossing": 0.5, "boundary": 0.5}
    assert set(got["input"]) == {"iou", "miou", "iou_by_band"}
    assert got["input"]["miou"] > 0  # the unmasked half of the GT scores as a prediction
    # the masked-area IoU, recomputed from the model's outputs
    from pmapnet.evaluate import eval_dataset, load_run

    run = load_run(pretrain_run, "cpu")
    data = eval_dataset(run, caches.val)
    batch = {k: torch.stack([data[i][k] for i in range(len(data))]) for k in data[0]}
    with torch.no_grad():
        out = run.model(batch)
    label = out["seg"].argmax(1)
    for c, name in enumerate(("divider", "ped_crossing", "boundary")):
        m, p, g = out["masked"][:, c + 1], label == c + 1, batch["gt"][:, c] > 0
        union = int(((p | g) & m).sum())
        expected = int((p & g & m).sum()) / union if union else None
        assert got["masked_area"]["iou"][name] == pytest.approx(expected)
    # deterministic: the eval mask is drawn at a fixed epoch
    again = eval_json(capsys, pretrain_run, caches.val, "--fps-runs", 0)
    assert without(again, "fps") == without(got, "fps")
    status, stdout, err = run_pmapnet(capsys, "eval", "--run", pretrain_run, "--cache", caches.val, "--fps-runs", 0)
    assert status == 0, err
    assert "MAE reconstruction of masked GT" in stdout and "masked area" in stdout and "masked input" in stdout


#: the relative rounding of a value written with 6 significant digits (metrics.csv): half a unit in the 6th
CSV_REL = 5e-6


def test_runs_trained_by_the_cli_load_and_match_their_validation(sd_run, caches, tmp_path, capsys):
    """pretrain-mae, then train --refine --freeze-sd --init-sd SD_RUN: S is exactly the SD run; eval's numbers
    are the runs' own last validation (metrics.csv)."""
    from pmapnet.engine.history import read_metrics

    sd_cfg = RunConfig.from_dict(read_toml(sd_run / "config.toml"))
    config = tmp_path / "hd.toml"
    config.write_text(to_toml(dataclasses.replace(sd_cfg, mae=MAE_TINY)))
    common = ["--train-cache", caches.train, "--val-cache", caches.val, "--config", config, "--quiet"]
    status, _, err = run_pmapnet(capsys, "pretrain-mae", *common, "--max-steps", 2, "--out", tmp_path / "pre")
    assert status == 0, err
    status, _, err = run_pmapnet(
        capsys, "train", *common, "--max-steps", 1, "--out", tmp_path / "ref", "--refine", tmp_path / "pre",
        "--freeze-sd", "--init-sd", sd_run,
    )  # fmt: skip
    assert status == 0, err
    refined = eval_json(capsys, tmp_path / "ref", caches.val, "--fps-runs", 0, "--no-ap")
    sd_only = eval_json(capsys, sd_run, caches.val, "--fps-runs", 0, "--no-ap")
    assert refined["S"] == sd_only
    last = read_metrics(tmp_path / "ref")[-1]
    six_digits = {"rel": CSV_REL}  # metrics.csv keeps 6 significant digits
    assert float(last["val_miou"]) == pytest.approx(refined["S+H"]["miou"], **six_digits)
    assert float(last["val_miou_S"]) == pytest.approx(refined["S"]["miou"], **six_digits)
    pre = eval_json(capsys, tmp_path / "pre", caches.val, "--fps-runs", 0, "--no-ap")
    last = read_metrics(tmp_path / "pre")[-1]
    assert pre["kind"] == "mae-pretrain" and pre["mask"]["mode"] == "random"
    assert float(last["val_miou"]) == pytest.approx(pre["miou"], **six_digits)
    assert float(last["val_input_miou"]) == pytest.approx(pre["input"]["miou"], **six_digits)
    masked = pre["masked_area"]["miou"]
    assert float(last["val_masked_miou"]) == pytest.approx(
        float("nan") if masked is None else masked, nan_ok=True, **six_digits
    )


# -- predict -------------------------------------------------------------------------------------------


def test_refine_predict_writes_S_and_SH(refine_run, caches, tmp_path, capsys):
    out = tmp_path / "p"
    status, stdout, err = run_pmapnet(
        capsys, "predict", "--run", refine_run, "--cache", caches.val, "--out", out, "--png", "--png-limit", 2
    )
    assert status == 0, err
    assert "(8x4x40x80) float16 probabilities (S+H; S in" in stdout
    info = json.loads((out / "predict.json").read_text())
    assert info["kind"] == "refine" and info["step"] == 7 and info["png"] == 2
    assert info["pred"]["file"] == "pred.npy" and info["pred_S"]["file"] == "pred_S.npy"
    for name in ("pred.npy", "pred_S.npy"):
        pred = np.load(out / name)
        assert pred.shape == (8, 4, 40, 80) and pred.dtype == np.float16
        assert np.allclose(pred.astype(np.float32).sum(axis=1), 1.0, atol=2e-3)
    import cv2

    picture = cv2.imread(str(out / "png" / "00001.png"))
    assert picture is not None and picture.shape[1] > 5 * 80  # SD | observed | S | S+H | GT
    assert sorted(p.name for p in (out / "png").iterdir()) == ["00000.png", "00001.png"]
    assert_no_leftovers(out)
    # sdprior eval-rasters on the files == pmapnet eval's S and S+H
    got = eval_json(capsys, refine_run, caches.val, "--fps-runs", 0)
    for name, key in (("pred.npy", "S+H"), ("pred_S.npy", "S")):
        status, stdout, err = run_cli(
            capsys, "eval-rasters", out / name, caches.val, "--json", "--range", TINY_RANGE, "--res", TINY_RES
        )
        assert status == 0, err
        assert json.loads(stdout) == without(got[key], "fps", "sd_mode")


# -- bench --------------------------------------------------------------------------------------------


def test_bench_refine_times_the_mae_head(tmp_path, capsys):
    from pmapnet.models import build_mae
    from sdprior.grid import EgoGrid

    config = tmp_path / "mae.toml"
    config.write_text(to_toml(RunConfig(mae=MAE_TINY)))
    status, stdout, err = run_pmapnet(
        capsys, "bench", "--refine", "--config", config, "--range", "24x12", "--res", "0.3", "--repeats", 2,
        "--threads", 1, "--json",
    )  # fmt: skip
    assert status == 0, err
    result = json.loads(stdout)
    assert {"ms_per_forward", "params", "train_step_ms", "peak_mem_mb"} <= set(result)
    assert result["model"] == "mae" and result["ms_per_forward"] > 0 and result["train_step_ms"] > 0
    expected = sum(p.numel() for p in build_mae(MAE_TINY, EgoGrid.make((24.0, 12.0), 0.3)).parameters())
    assert result["params"] == expected
    assert result["tokens"] == 5 * 10 and result["embed_dim"] == MAE_TINY.vit_dim  # 40 x 80 px, patch 8
    status, stdout, err = run_pmapnet(
        capsys, "bench", "--refine", "--config", config, "--variant", "reference", "--range", "24x12",
        "--repeats", 1, "--threads", 1,
    )  # fmt: skip
    assert status == 0, err
    assert stdout.startswith("MAE head (reference, patch 8, embed 32, depth 1, 50 tokens), 24x12 m @ 0.3 m")


def test_bench_refine_default_size_is_the_reference(monkeypatch):
    """Without a config, the MAE is MAEConfig() (P-MapNet's size); checked without building it."""
    import pmapnet.bench
    from pmapnet.config import MAEConfig
    from pmapnet.models import MapMAE

    seen = []

    class Built(Exception):
        pass

    def capture(cfg, grid):
        seen.append((cfg, grid))
        raise Built  # stop before anything is built

    def refuse(self, *args, **kwargs):
        raise AssertionError("bench_mae built a MapMAE without going through pmapnet.bench.build_mae")

    monkeypatch.setattr(pmapnet.bench, "build_mae", capture)
    monkeypatch.setattr(MapMAE, "__init__", refuse)
    with pytest.raises(Built):
        pmapnet.bench.bench_mae()
    assert len(seen) == 1
    assert seen[0][0] == MAEConfig() and seen[0][1].range_m == (120.0, 60.0) and seen[0][1].resolution == 0.3


# -- refusals -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["bench", "--refine", "--fusion", "none"], "--fusion does not apply to --refine"),
        (["bench", "--refine", "--bev-channels", "8"], "--bev-channels does not apply to --refine"),
        (["bench", "--refine", "--config", "{bad_mae}"], "unknown config key mae.patchh"),
        (["bench", "--refine", "--config", "{bad_heads}"], "mae.vit_dim (32) must be a multiple of mae.heads (3)"),
        (["bench", "--refine", "--range", "24x12", "--res", "0.7"], "--range"),
        (["eval", "--run", "{pretrain}", "--cache", "{val}", "--sd", "none"], "MAE pre-training run; it reads no SD"),
        (["eval", "--run", "{pretrain}", "--cache", "{grid2}"], "was trained on 24x12 m"),
        (["eval", "--run", "{refine}", "--cache", "{cat4}"], "has 4 SD channels"),
        (
            ["predict", "--run", "{pretrain}", "--cache", "{val}", "--out", "{tmp}/p"],
            "is a mae-pretrain run ('pmapnet pretrain-mae'); predict takes a run of 'pmapnet train' or",
        ),
    ],
)
def test_refusals(refine_run, pretrain_run, caches, tmp_path, capsys, argv, fragment):
    (tmp_path / "bad_mae.toml").write_text("[mae]\npatchh = 4\n")
    (tmp_path / "bad_heads.toml").write_text("[mae]\nembed_dim = 32\nheads = 3\n")  # the ViT width's old name
    names = {
        "bad_mae": tmp_path / "bad_mae.toml",
        "bad_heads": tmp_path / "bad_heads.toml",
        "pretrain": pretrain_run,
        "refine": refine_run,
        "val": caches.val,
        "grid2": caches.grid2,
        "cat4": caches.cat4,
        "tmp": tmp_path,
    }
    argv = [a.format(**names) for a in argv]
    status, _, err = run_pmapnet(capsys, *argv, *(["--fps-runs", "0"] if argv[0] == "eval" else []))
    assert_one_line_error(status, err, fragment, prog="pmapnet")
    assert not (tmp_path / "p").exists()
