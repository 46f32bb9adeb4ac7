"""The HD prior's training side: ``pmapnet pretrain-mae`` (GT only, exact resume, DDP), ``pmapnet train
--refine`` (S and S+H from one run, --freeze-sd, --init-sd), the [mae] / [refine] tables, one-line errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from conftest import (  # noqa: E402
    REPO,
    assert_no_leftovers,
    assert_one_line_error,
    mae_tiny,
    quiet_pretrain,
    quiet_train,
    run_pmapnet,
)

from pmapnet.cli import main  # noqa: E402
from pmapnet.config import MAE_CPU_SMALL, MAE_TINY, RefineConfig, RunConfig, load_config, read_toml, to_toml  # noqa: E402
from pmapnet.engine.history import read_metrics  # noqa: E402
from pmapnet.errors import ConfigError, RunError  # noqa: E402
from pmapnet.runs.checkpoint import read_checkpoint  # noqa: E402
from pmapnet.runs.kinds import KINDS, mae_weights, open_run  # noqa: E402
from pmapnet.runs.layout import read_run_info  # noqa: E402


def run_kind(run_dir) -> str:
    """The kind a run directory's ``run.json`` records."""
    return read_run_info(run_dir)["kind"]


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("mae-config") / "tiny.toml"
    path.write_text(to_toml(mae_tiny(), sections=None))
    return path


@pytest.fixture(scope="module")
def pretrain_run(caches, config, tmp_path_factory):
    """A tiny MAE pre-trained through the CLI: 8 steps (2 epochs of the 16-sample cache)."""
    out = tmp_path_factory.mktemp("mae-run") / "mae"
    status = main(
        ["pretrain-mae", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config]
        + ["--epochs", "2", "--out", out, "--quiet"]
    )
    assert status == 0
    return out


@pytest.fixture(scope="module")
def sd_run(caches, config, tmp_path_factory):
    """A tiny SD run (2 steps) for --init-sd."""
    out = tmp_path_factory.mktemp("sd-run") / "sd"
    quiet_train(caches.val, caches.val, out, config=config, overrides={"train.max_steps": 2, "train.epochs": 0})
    return out


# -- configuration -------------------------------------------------------------------------------------


def test_mae_and_refine_tables():
    assert load_config(REPO / "configs" / "cpu-small.toml").mae == MAE_CPU_SMALL
    refine = RunConfig(mae=MAE_TINY.replace(mask={"mode": "grid"}), refine=RefineConfig("r", True, "probabilities"))
    import tomllib

    assert RunConfig.from_dict(tomllib.loads(to_toml(refine))) == refine
    assert "[mae]" not in to_toml(RunConfig()) and "[refine]" not in to_toml(RunConfig())  # SD runs: as before
    for table, fragment in [
        ({"mae": {"embed_dims": 8}}, "unknown config key mae.embed_dims"),
        ({"mae": {"mask": {"ratios": 0.5}}}, "unknown config key mae.mask.ratios"),
        ({"refine": {"mae": "x"}}, "unknown config key refine.mae"),
        ({"refine": {"mae_run": "x", "input": "softmax"}}, "refine.input: unknown value 'softmax'"),
        ({"refine": {"freeze_sd": True}}, "refine.freeze_sd is set but refine.mae_run is not"),
        ({"mae": {"mask": {"ratio": 1.5}}}, "mask.ratio must be a number in [0, 1]"),
    ]:
        with pytest.raises(ConfigError) as info:
            RunConfig.from_dict(table, "cfg.toml")
        assert fragment in str(info.value) and "\n" not in str(info.value), info.value


# -- pre-training ---------------------------------------------------------------------------------------


def test_pretrain_writes_the_run(pretrain_run, caches):
    assert {p.name for p in pretrain_run.iterdir()} == {
        "config.toml",
        "run.json",
        "checkpoint.pt",
        "metrics.csv",
        "steps.csv",
    }
    assert run_kind(pretrain_run) == "mae-pretrain"
    info = json.loads((pretrain_run / "run.json").read_text())
    assert info["inputs"]["train_cache"]["sd_channels"] == 0  # no SD raster read
    saved = RunConfig.from_dict(read_toml(pretrain_run / "config.toml"))
    assert saved.mae == MAE_TINY and "[mae.mask]" in (pretrain_run / "config.toml").read_text()
    ckpt = read_checkpoint(pretrain_run / "checkpoint.pt")
    assert ckpt["kind"] == "mae-pretrain" and ckpt["step"] == 8
    assert ckpt["model"] and all(k.startswith("mae.") for k in ckpt["model"])
    rows = read_metrics(pretrain_run)
    assert [r["epoch"] for r in rows] == ["1", "2"]
    for key in ("val_miou", "val_masked_miou", "val_masked_iou_divider", "val_input_miou", "train_loss"):
        assert rows[-1][key] != "", key
    # the masked input scores nothing on what was masked (zeroed = background); the reconstruction is scored
    # there: recomputed from the saved model on the validation cache, it is metrics.csv's val_masked_miou
    from pmapnet.evaluate import eval_dataset, load_run
    from pmapnet.scoring import MaskedAreaIoU

    run = load_run(pretrain_run, "cpu")
    data = eval_dataset(run, caches.val)
    batch = {k: torch.stack([data[i][k] for i in range(len(data))]) for k in data[0]}
    with torch.no_grad():
        out = run.model(batch)
    given, rebuilt = MaskedAreaIoU(), MaskedAreaIoU()
    given.update(out["input"], batch["gt"], out["masked"])
    rebuilt.update(out["seg"], batch["gt"], out["masked"])
    assert given.result()["miou"] == 0.0, given.result()
    assert float(rows[-1]["val_masked_miou"]) == pytest.approx(rebuilt.result()["miou"], rel=1e-5)
    stored = open_run(pretrain_run / "checkpoint.pt", "MAE pre-training run", ("mae-pretrain",))
    state = mae_weights(stored)
    assert stored.config.mae == MAE_TINY and stored.grid.to_dict() == ckpt["grid"]
    assert set(state) == {k[4:] for k in ckpt["model"]}


def test_pretrain_reads_no_sd(caches, tmp_path, monkeypatch):
    """GT only: no batch carries "sd" (the cache is opened without it) and the SD path is never taken."""
    import pmapnet.data
    import pmapnet.losses

    def no_sd(*args, **kwargs):
        raise AssertionError("pre-training read an SD raster")

    monkeypatch.setattr(pmapnet.data.MapDataset, "_sd", no_sd)
    seen = []
    original = pmapnet.losses.PMapNetLoss.forward

    def spy(self, outputs, batch):
        seen.append(set(batch))
        return original(self, outputs, batch)

    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", spy)
    result = quiet_pretrain(caches.val, caches.val, tmp_path / "run", config=mae_tiny(**{"train.max_steps": 1}))
    assert result.step == 1 and seen == [{"gt", "instances", "directions", "index"}]


def test_pretrain_resume_continues_exactly(caches, tmp_path):
    """3 steps, stop, resume to 6 == 6 in one go (bit for bit), across an epoch boundary, with dropout."""
    cfg = mae_tiny(**{"train.max_steps": 6, "train.epochs": 0, "optim.step_size": 1}).override({"mae.dropout": 0.1})
    whole = quiet_pretrain(caches.train, caches.val, tmp_path / "whole", config=cfg)
    part = quiet_pretrain(caches.train, caches.val, tmp_path / "part", config=cfg, overrides={"train.max_steps": 3})
    assert part.losses == whole.losses[:3]
    rest = quiet_pretrain(caches.train, caches.val, tmp_path / "part", resume=True, overrides={"train.max_steps": 6})
    assert rest.losses == whole.losses[3:]
    a = read_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    b = read_checkpoint(tmp_path / "part" / "checkpoint.pt")
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert b["history"][-1]["val_masked_miou"] == a["history"][-1]["val_masked_miou"]


# -- refinement -----------------------------------------------------------------------------------------


def test_refine_run_holds_s_and_s_plus_h(caches, config, pretrain_run, tmp_path, capsys):
    """train --refine: kind "refine", the MAE's [mae] adopted, S and S+H load from the run alone."""
    mae_copy = tmp_path / "mae-copy"
    shutil.copytree(pretrain_run, mae_copy)
    out = tmp_path / "refine"
    status, stdout, err = run_pmapnet(
        capsys, "train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config,
        "--refine", mae_copy, "--refine-input", "probabilities", "--max-steps", 4, "--out", out, "--quiet",
    )  # fmt: skip
    assert status == 0, err
    assert "(S+H; S " in stdout
    assert run_kind(out) == "refine"
    saved = RunConfig.from_dict(read_toml(out / "config.toml"))
    assert saved.mae == MAE_TINY and saved.refine.input == "probabilities"
    assert saved.refine.mae_run == os.path.abspath(mae_copy)
    rows = read_metrics(out)
    assert rows[-1]["val_miou"] != "" and rows[-1]["val_miou_S"] != "" and rows[-1]["val_iou_S_boundary"] != ""
    ckpt = read_checkpoint(out / "checkpoint.pt")
    keys = set(ckpt["model"])
    assert ckpt["kind"] == "refine" and keys == {k for k in keys if k.startswith(("sd_model.", "mae."))}
    assert any(k.startswith("sd_model.") for k in keys) and any(k.startswith("mae.") for k in keys)

    shutil.rmtree(mae_copy)  # the run needs its MAE run no more: it reloads and resumes alone
    from pmapnet.evaluate import eval_dataset, load_run

    run = load_run(out, "cpu")
    dataset = eval_dataset(run, caches.val)
    with torch.no_grad():
        outputs = run.model({k: v[None] for k, v in dataset[0].items()})
    assert outputs["seg"].shape == outputs["sd_seg"].shape == (1, 4, 40, 80)
    status, _, err = run_pmapnet(
        capsys, "train", "--train-cache", caches.train, "--val-cache", caches.val, "--out", out, "--resume",
        "--max-steps", 5, "--quiet",
    )  # fmt: skip
    assert status == 0, err
    assert read_checkpoint(out / "checkpoint.pt")["step"] == 5


def test_refine_starts_from_the_pretrained_mae_and_the_sd_run(caches, config, pretrain_run, sd_run):
    cfg = RunConfig.from_dict(read_toml(config)).override(
        {"refine.mae_run": str(pretrain_run), "refine.init_sd": str(sd_run)}
    )
    model = KINDS["refine"].build(cfg, tiny_grid(caches))
    KINDS["refine"].init_weights(model, cfg)
    mae = read_checkpoint(pretrain_run / "checkpoint.pt")["model"]
    sd = read_checkpoint(sd_run / "checkpoint.pt")["model"]
    for key, value in model.state_dict().items():
        source = mae[key] if key.startswith("mae.") else sd[key[len("sd_model.") :]]
        assert torch.equal(value, source), key


def tiny_grid(caches):
    from sdprior.cache import CacheDataset

    return CacheDataset(caches.val).grid


@pytest.mark.parametrize("freeze", [True, False])
def test_freeze_sd_keeps_the_sd_model(caches, config, pretrain_run, sd_run, tmp_path, freeze):
    """--freeze-sd: every SD weight and buffer stays the SD run's; without it both parts train."""
    overrides = {
        "refine.mae_run": str(pretrain_run),
        "refine.init_sd": str(sd_run),
        "refine.freeze_sd": freeze,
        "train.max_steps": 2,
        "train.epochs": 0,
    }
    quiet_train(caches.val, caches.val, tmp_path / "run", config=config, overrides=overrides)
    after = read_checkpoint(tmp_path / "run" / "checkpoint.pt")["model"]
    sd = read_checkpoint(sd_run / "checkpoint.pt")["model"]
    mae = read_checkpoint(pretrain_run / "checkpoint.pt")["model"]
    same_sd = [torch.equal(after[f"sd_model.{k}"], v) for k, v in sd.items()]
    assert all(same_sd) if freeze else not all(same_sd)
    assert not all(torch.equal(after[k], v) for k, v in mae.items())  # the MAE head trains either way


# -- bad inputs -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (["--train-cache", "nogt"], ["has no ground truth ('gt'; MAE pre-training learns from it)"]),
        (["--val-cache", "grid2"], ["differ in grid: 24x12 m @ 0.3 m", "48x24 m"]),
        (["--config", "unknown-key"], ["unknown config key mae.embed_dims"]),
        (["--config", "ratio-none"], ["mae.mask.ratio (--ratio) = 0.5 is set but mae.mask.mode (--mask) is 'none'"]),
        (["--ratio", "1.5"], ["argument --ratio: must be a number in [0, 1]; got '1.5'"]),
        (["--ratio", "-0.1"], ["argument --ratio: must be a number in [0, 1]"]),
        (
            ["--ratio", "0.5", "--mask", "none"],
            ["--ratio", "--mask", "is 'none': a fixed ratio applies to the random mask only"],
        ),
        (["--mask", "stripes"], ["argument --mask: invalid choice: 'stripes'"]),
        (["--resume"], ["nothing to resume"]),
    ],
)
def test_pretrain_refusals(caches, config, tmp_path, capsys, argv, fragments):
    (tmp_path / "unknown-key.toml").write_text("[mae]\nembed_dims = 8\n")
    (tmp_path / "ratio-none.toml").write_text('[mae.mask]\nmode = "none"\nratio = 0.5\n')
    args = {"--train-cache": caches.train, "--val-cache": caches.val, "--config": config}
    rest = list(argv)
    for flag in list(args):
        if flag in rest:
            value = rest.pop(rest.index(flag) + 1)
            rest.remove(flag)
            args[flag] = getattr(caches, value, tmp_path / f"{value}.toml")
    out = tmp_path / "run"
    status, _, err = run_pmapnet(
        capsys, "pretrain-mae", *[v for kv in args.items() for v in kv], "--out", out, "--max-steps", 1, *rest
    )
    assert_one_line_error(status, err, *fragments, prog="pmapnet")
    assert not out.exists()
    assert_no_leftovers(tmp_path, "run")


@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (
            ["--refine", "SD"],
            ["is a 'sd' run of 'pmapnet train'; the MAE pre-training run must be a run of 'pmapnet pretrain-mae'"],
        ),
        (["--refine", "nowhere"], ["MAE pre-training run not found"]),
        (["--refine", "MAE", "--grid2"], ["was trained on 24x12 m @ 0.3 m; this run's caches are 48x24 m"]),
        (
            ["--refine", "MAE", "--init-sd", "MAE"],
            ["is a 'mae-pretrain' run of 'pmapnet pretrain-mae'; the SD run must be a run of 'pmapnet train'"],
        ),
        (
            ["--freeze-sd"],
            ["--freeze-sd", "is set but refine.mae_run (--refine) is not: it applies to refine runs only"],
        ),
        (["--init-sd", "SD"], ["--init-sd", "is set but refine.mae_run (--refine) is not"]),
        (["--refine-input", "probabilities"], ["--refine-input", "is set but refine.mae_run (--refine) is not"]),
    ],
)
def test_refine_refusals(caches, config, pretrain_run, sd_run, tmp_path, capsys, argv, fragments):
    paths = {"SD": sd_run, "MAE": pretrain_run, "nowhere": tmp_path / "nowhere"}
    train_cache, val_cache = (caches.grid2, caches.grid2) if "--grid2" in argv else (caches.train, caches.val)
    rest = [str(paths.get(a, a)) for a in argv if a != "--grid2"]
    out = tmp_path / "run"
    before = sorted(p.name for p in pretrain_run.iterdir())
    status, _, err = run_pmapnet(
        capsys, "train", "--train-cache", train_cache, "--val-cache", val_cache, "--config", config, "--out", out,
        "--max-steps", 1, *rest,
    )  # fmt: skip
    assert_one_line_error(status, err, *fragments, prog="pmapnet")
    assert not out.exists() and sorted(p.name for p in pretrain_run.iterdir()) == before


def test_resume_needs_the_command_of_the_run(caches, pretrain_run, sd_run, capsys):
    status, _, err = run_pmapnet(
        capsys, "train", "--train-cache", caches.train, "--val-cache", caches.val, "--out", pretrain_run, "--resume"
    )
    assert_one_line_error(
        status, err, "is a 'mae-pretrain' run; continue it with 'pmapnet pretrain-mae", prog="pmapnet"
    )
    status, _, err = run_pmapnet(
        capsys, "pretrain-mae", "--train-cache", caches.val, "--val-cache", caches.val, "--out", sd_run, "--resume"
    )
    assert_one_line_error(status, err, "is a 'sd' run; continue it with 'pmapnet train", prog="pmapnet")
    with pytest.raises(RunError, match="is a 'sd' run of 'pmapnet train'; the MAE pre-training run must be a run of"):
        open_run(sd_run, "MAE pre-training run", ("mae-pretrain",))


def test_without_torch_one_line(tmp_path):
    """No PyTorch (a fake 'torch' that fails to import comes first): a command that runs PyTorch fails with
    one line naming the extra, exit 2; parsing needs no torch, so --help and --version still work."""
    fake = tmp_path / "fake"
    (fake / "torch").mkdir(parents=True)
    (fake / "torch" / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake), str(REPO)])}

    def pmapnet(*command: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "pmapnet", *command],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
            timeout=60,
        )

    for command in ("train", "pretrain-mae"):
        done = pmapnet(command, "--train-cache", "a", "--val-cache", "b")
        assert_one_line_error(
            done.returncode, done.stderr, "PyTorch cannot be imported", "(pip install 'sdprior[model]')", prog="pmapnet"
        )
    done = pmapnet("pretrain-mae", "--help")
    assert done.returncode == 0 and done.stdout.startswith("usage: pmapnet pretrain-mae") and done.stderr == ""
    done = pmapnet("--version")
    assert done.returncode == 0 and done.stdout.strip() == "pmapnet 0.3.0", (done.stdout, done.stderr)


# -- distributed ----------------------------------------------------------------------------------------


def test_pretrain_two_processes_equal_one(caches, tmp_path):
    """torchrun pretrain-mae on 2 processes == 1 process up to float rounding (as test_pmapnet_ddp)."""
    cfg = mae_tiny(**{"train.max_steps": 2, "train.epochs": 0, "loss.direction_weight": 0.0})
    path = tmp_path / "ddp.toml"
    path.write_text(to_toml(cfg, sections=None))
    quiet_pretrain(caches.val, caches.val, tmp_path / "one", config=path)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "pmapnet"]
    command += ["pretrain-mae", "--train-cache", caches.val, "--val-cache", caches.val, "--config", path]
    command += ["--out", tmp_path / "two", "--quiet"]
    done = subprocess.run([str(c) for c in command], env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    a = read_checkpoint(tmp_path / "one" / "checkpoint.pt")
    b = read_checkpoint(tmp_path / "two" / "checkpoint.pt")
    assert (a["world_size"], b["world_size"], a["step"], b["step"]) == (1, 2, 2, 2)
    ra, rb = a["history"][-1], b["history"][-1]
    assert rb["train_loss"] == pytest.approx(ra["train_loss"], rel=2e-5)
    for key in ("val_miou", "val_masked_miou", "val_input_miou"):
        assert rb[key] == pytest.approx(ra[key], abs=2e-3), key
    assert rb["val_input_miou"] == ra["val_input_miou"]  # the masks are per sample: identical on any ranks
