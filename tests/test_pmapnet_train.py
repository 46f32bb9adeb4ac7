"""pmapnet training: run configuration, sampling, a tiny model that learns, exact resume, run directories."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import REPO, quiet_train, tiny  # noqa: E402

from pmapnet.config import CPU_SMALL, RunConfig, load_config, read_toml, to_toml  # noqa: E402
from pmapnet.data import GlobalBatchSampler  # noqa: E402
from pmapnet.engine.history import read_metrics  # noqa: E402
from pmapnet.errors import ConfigError, DataError, RunError  # noqa: E402
from pmapnet.runs.checkpoint import read_checkpoint  # noqa: E402

CONFIGS = sorted((REPO / "configs").glob("*.toml"))


# -- configuration -------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads_and_validates(path):
    cfg = load_config(path)
    assert cfg.data.range_m is not None and cfg.data.resolution is not None
    assert load_config_roundtrip(cfg) == cfg


def test_shipped_configs_are_the_papers():
    by_name = {p.name: load_config(p) for p in CONFIGS}
    assert set(by_name) >= {"pmapnet-60m.toml", "pmapnet-120m.toml", "pmapnet-240m.toml", "cpu-small.toml"}
    expected = {"pmapnet-60m.toml": ((60, 30), 0.15, 2), "pmapnet-120m.toml": ((120, 60), 0.3, 4)}
    expected["pmapnet-240m.toml"] = ((240, 60), 0.3, 8)
    for name, (range_m, res, batch) in expected.items():
        cfg = by_name[name]
        assert cfg.data.range_m == range_m and cfg.data.resolution == res and cfg.train.batch_size == batch
        assert cfg.model == RunConfig().model  # the reference model (C+L, 192 channels)
        assert (cfg.optim.lr, cfg.optim.weight_decay, cfg.optim.step_size, cfg.optim.gamma, cfg.optim.grad_clip) == (
            5e-4,
            1e-7,
            3,
            0.1,
            5.0,
        )
    small = by_name["cpu-small.toml"]
    assert small.model == CPU_SMALL and small.data.range_m == (120, 60) and small.data.resolution == 0.3


def load_config_roundtrip(cfg: RunConfig) -> RunConfig:
    import tomllib

    return RunConfig.from_dict(tomllib.loads(to_toml(cfg)))


def test_toml_roundtrip_and_overrides():
    cfg = tiny(**{"model.fusion": "cnn-concat", "data.sd_noise_xy_m": 2.0, "data.range_m": [24, 12]})
    assert cfg.model.fusion == "cnn-concat" and cfg.data.range_m == (24.0, 12.0)
    assert load_config_roundtrip(cfg) == cfg
    assert cfg.override({"model.observed.range_ahead_m": 10.0}).model.observed.range_ahead_m == 10.0


@pytest.mark.parametrize(
    ("table", "fragment"),
    [
        ({"train": {"bacth_size": 4}}, "unknown config key train.bacth_size"),
        ({"model": {"fusoin": "none"}}, "unknown config key model.fusoin"),
        ({"model": {"observed": {"range_m": 3}}}, "unknown config key model.observed.range_m"),
        ({"modle": {}}, "unknown config section [modle]"),
        ({"train": {"batch_size": 0}}, "train.batch_size must be a positive integer"),
        ({"train": {"epochs": 0, "max_steps": 0}}, "both 0"),
        ({"train": {"device": "tpu"}}, "train.device"),
        ({"optim": {"lr": -1}}, "optim.lr must be a positive number"),
        (
            {"model": {"fusion": "sum"}},
            "model.fusion: unknown value 'sum'; use one of: none, concat, cnn-concat, cross-attn, or module:Class",
        ),
        ({"loss": {"seg": "dice"}}, "loss.seg"),
        ({"data": {"range_m": [1, 2, 3]}}, "data.range_m"),
    ],
)
def test_bad_config_names_the_key(table, fragment):
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict(table, "cfg.toml")
    message = str(info.value)
    assert fragment in message and "\n" not in message and message.startswith("cfg.toml: ")


def test_config_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nepochs = 3\n")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_config(bad)


# -- sampling ------------------------------------------------------------------------------------------


def test_global_batches_are_split_across_ranks():
    one = GlobalBatchSampler(18, 4, seed=3)
    two = [GlobalBatchSampler(18, 4, world_size=2, rank=r, seed=3) for r in range(2)]
    for epoch in (0, 1):
        for s in (one, *two):
            s.set_epoch(epoch)
        batches = list(one)
        assert len(batches) == 4  # 18 // 4; the incomplete batch is dropped
        per_rank = [list(s) for s in two]
        for k, batch in enumerate(batches):
            assert all(e == epoch for e, _ in batch)
            assert sorted(per_rank[0][k] + per_rank[1][k]) == sorted(batch)
            assert len(per_rank[0][k]) == len(per_rank[1][k]) == 2
    one.set_epoch(0)
    first = list(one)
    one.set_epoch(1)
    assert list(one) != [[(1, i) for _, i in b] for b in first]  # a new order each epoch
    one.set_epoch(0, skip=3)
    assert list(one) == first[3:]
    with pytest.raises(ConfigError, match="multiple of the 3 processes"):
        GlobalBatchSampler(18, 4, world_size=3)
    with pytest.raises(DataError, match="fewer than one batch"):
        GlobalBatchSampler(3, 4)


# -- training ------------------------------------------------------------------------------------------


def test_tiny_model_learns_a_few_samples(caches, tmp_path):
    """Overfit the 8 validation samples: loss falls, validation IoU rises far above a blank prediction."""
    from sdprior.metrics import Evaluator

    cfg = tiny(**{"train.max_steps": 40, "train.epochs": 0, "optim.lr": 4e-3})
    result = quiet_train(caches.val, caches.val, tmp_path / "run", config=cfg)
    assert result.step == 40 and len(result.losses) == 40 and result.finished
    assert np.mean(result.losses[-5:]) < 0.75 * np.mean(result.losses[:3])
    blank = Evaluator(_grid(caches.val), ap=False)
    gt = np.stack([np.asarray(s["gt"]) for s in _cache(caches.val)])
    blank.update(np.zeros((len(gt), 3, 40, 80), np.uint8), gt)
    assert blank.result()["miou"] == 0.0
    mious = [row["val_miou"] for row in result.history]
    assert max(mious[-3:]) > max(0.15, 2 * mious[0]), mious  # blank scores 0
    rows = read_metrics(tmp_path / "run")
    assert len(rows) == len(result.history) == 20  # 8 samples / batch 4 = 2 steps an epoch
    assert rows[-1]["step"] == "40" and rows[-1]["complete"] == "1"
    assert math.isclose(float(rows[-1]["val_miou"]), mious[-1], rel_tol=1e-5)
    assert {"val_iou_divider", "val_iou_ped_crossing", "val_iou_boundary", "val_miou_0-12", "lr", "seconds"} <= set(
        rows[0]
    )
    assert float(rows[0]["samples_per_s"]) > 0


def _cache(path):
    from sdprior.cache import CacheDataset

    return CacheDataset(path)


def _grid(path):
    return _cache(path).grid


def test_resume_continues_exactly(caches, tmp_path):
    """3 steps, stop, resume to 6 == 6 steps in one go: same losses (bit for bit) and weights, across an
    epoch boundary (16 samples, batch 4), with dropout, SD dropout and online SD noise drawing RNG."""
    cfg = tiny(
        **{
            "train.max_steps": 6,
            "train.epochs": 0,
            "model.sd_dropout": 0.3,
            "data.sd_noise_xy_m": 1.0,
            "data.sd_noise_yaw_deg": 2.0,
            "optim.step_size": 1,
        }
    )
    assert cfg.model.dropout > 0
    whole = quiet_train(caches.train, caches.val, tmp_path / "whole", config=cfg)
    part = quiet_train(caches.train, caches.val, tmp_path / "part", config=cfg, overrides={"train.max_steps": 3})
    assert part.losses == whole.losses[:3]
    ckpt = read_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert (ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]) == (3, 0, 3)
    rest = quiet_train(
        caches.train, caches.val, tmp_path / "part", resume=True, overrides={"train.max_steps": 6, "train.epochs": 0}
    )
    assert rest.losses == whole.losses[3:]
    a = read_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    b = read_checkpoint(tmp_path / "part" / "checkpoint.pt")
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert a["scheduler"] == b["scheduler"] and a["optimizer"]["param_groups"][0]["lr"] == 5e-4 * 0.1
    # the history of the resumed run: epoch 1 partial (step 3), epoch 1 complete (4), epoch 2 partial (6)
    assert [(r["epoch"], r["step"], r["complete"]) for r in b["history"]] == [(1, 3, 0), (1, 4, 1), (2, 6, 0)]
    assert [(r["epoch"], r["step"]) for r in a["history"]] == [(1, 4), (2, 6)]
    assert b["history"][-1]["val_miou"] == a["history"][-1]["val_miou"]
    done = quiet_train(caches.train, caches.val, tmp_path / "part", resume=True)
    assert done.losses == [] and done.step == 6  # nothing left to do


def test_checkpoint_every(caches, tmp_path, monkeypatch):
    cfg = tiny(**{"train.max_steps": 3, "train.epochs": 0, "train.checkpoint_every": 2})
    seen = []
    import pmapnet.engine.fit

    original = pmapnet.engine.fit.write_checkpoint

    def spy(path, payload):
        seen.append(payload["step"])
        return original(path, payload)

    monkeypatch.setattr(pmapnet.engine.fit, "write_checkpoint", spy)
    quiet_train(caches.train, caches.val, tmp_path / "run", config=cfg)
    assert seen == [2, 3]
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.startswith(".")]  # no temporary files


def test_run_directory_rules(caches, tmp_path):
    cfg = tiny(**{"train.max_steps": 1, "train.epochs": 0})
    out = tmp_path / "run"
    quiet_train(caches.train, caches.val, out, config=cfg)
    assert {p.name for p in out.iterdir()} == {"config.toml", "run.json", "checkpoint.pt", "metrics.csv", "steps.csv"}
    saved = RunConfig.from_dict(read_toml(out / "config.toml"))
    assert saved == cfg  # sd_channels (1) already matched the cache
    with pytest.raises(RunError, match="holds a run; resume it, or choose another output directory"):
        quiet_train(caches.train, caches.val, out, config=cfg)
    with pytest.raises(RunError, match="nothing to resume"):
        quiet_train(caches.train, caches.val, tmp_path / "other", resume=True)
    with pytest.raises(ConfigError, match="trained with model.fusion = 'cross-attn'"):
        quiet_train(caches.train, caches.val, out, resume=True, overrides={"model.fusion": "none"})
    with pytest.raises(DataError, match="holds other samples; resume with the same training cache"):
        quiet_train(caches.val, caches.val, out, resume=True, overrides={"train.max_steps": 2})
    with pytest.raises(DataError, match="the config is for a 120x60 m range"):
        quiet_train(caches.train, caches.val, tmp_path / "r2", config=cfg.override({"data.range_m": [120, 60]}))
    assert not (tmp_path / "r2").exists()


def test_resume_with_a_config_compares_only_the_tables_the_run_uses(caches, tmp_path):
    """A resume may repeat the run's config; keys of tables the run's kind does not use (an SD run's [mae])
    are not compared, those it uses are (test_pmapnet_extension.py tests the CLI cases)."""
    cfg = tiny(**{"train.max_steps": 1, "train.epochs": 0})
    out = tmp_path / "run"
    quiet_train(caches.train, caches.val, out, config=cfg)
    unused = cfg.override({"mae.depth": 3, "train.max_steps": 2})
    assert quiet_train(caches.train, caches.val, out, resume=True, config=unused).step == 2
    with pytest.raises(ConfigError, match=r"optim.lr = 0.0005 \(asked: 0.001\)"):
        quiet_train(caches.train, caches.val, out, resume=True, config=cfg.override({"optim.lr": 1e-3}))


def test_failure_before_the_first_checkpoint_leaves_no_run_dir(caches, tmp_path, monkeypatch):
    import pmapnet.losses

    def broken(self, outputs, batch):
        raise RuntimeError("boom")

    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", broken)
    with pytest.raises(RuntimeError, match="boom"):
        quiet_train(caches.train, caches.val, tmp_path / "run", config=tiny(**{"train.max_steps": 1}))
    assert not (tmp_path / "run").exists()


def test_sd_channels_follow_the_cache(caches, tmp_path):
    cfg = tiny(**{"train.max_steps": 1, "train.epochs": 0, "model.fusion": "concat"})
    result = quiet_train(caches.cat4, caches.cat4, tmp_path / "run", config=cfg)
    assert result.step == 1
    assert RunConfig.from_dict(read_toml(tmp_path / "run" / "config.toml")).model.sd_channels == 4


def test_metrics_csv_is_plain_csv(caches, tmp_path):
    quiet_train(caches.train, caches.val, tmp_path / "run", config=tiny(**{"train.epochs": 1}))
    with open(tmp_path / "run" / "metrics.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:5] == ["epoch", "step", "complete", "train_loss", "val_miou"]
    assert len(rows) == 2 and rows[1][:3] == ["1", "4", "1"]
    assert Path(tmp_path / "run" / "run.json").read_text().count("samples_sha256") == 2


def test_worker_processes_give_the_same_run(caches, tmp_path):
    """DataLoader workers (spawned, each loading the SD-map store for online noise) change nothing."""
    cfg = tiny(**{"train.max_steps": 2, "train.epochs": 0, "data.sd_noise_xy_m": 1.5})
    inline = quiet_train(caches.train, caches.val, tmp_path / "inline", config=cfg)
    workers = quiet_train(caches.train, caches.val, tmp_path / "workers", config=cfg, overrides={"train.workers": 1})
    assert workers.losses == inline.losses
    assert workers.history[-1]["val_miou"] == inline.history[-1]["val_miou"]
