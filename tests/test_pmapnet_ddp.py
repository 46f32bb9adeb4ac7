"""Distributed training: 2 real processes (torchrun, gloo on CPU) compute what one process computes."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from conftest import REPO, quiet_train, tiny  # noqa: E402

from pmapnet.config import to_toml  # noqa: E402
from pmapnet.data import MapDataset  # noqa: E402
from pmapnet.runs.checkpoint import read_checkpoint  # noqa: E402


def test_two_processes_equal_one(caches, tmp_path):
    """Same global batch (4 = 2 processes x 2), synchronised batch norm, per-sample seeded simulation:
    the 2-process run's loss, validation metrics (merged over the ranks) and weights equal the one-process
    run's up to float rounding. Two steps (one epoch of the 8-sample cache): float32 rounding in this
    model is ~1e-4 of its outputs (a float64 run differs from a float32 one as much as these two runs do),
    and Adam's normalised steps amplify it where a gradient is near zero, so longer runs drift apart
    slowly while staying equally good. Dropout is off (its draws are per process) and so is the direction
    loss (it is normalised by the line pixels of each process's batch, not of the global one)."""
    cfg = tiny(
        **{
            "train.max_steps": 2,
            "train.epochs": 0,
            "model.dropout": 0.0,
            "loss.direction_weight": 0.0,
            "optim.step_size": 1,
        }
    )
    config = tmp_path / "ddp.toml"
    config.write_text(to_toml(cfg))
    quiet_train(caches.val, caches.val, tmp_path / "one", config=config)

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    command += ["-m", "pmapnet", "train", "--train-cache", caches.val, "--val-cache", caches.val]
    command += ["--config", config, "--out", tmp_path / "two", "--quiet"]
    done = subprocess.run([str(c) for c in command], env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("run ") == 1  # only rank 0 prints
    # no Python warning a user must learn to ignore (torch 2.13 deprecates the autograd-aware all_reduce)
    assert "pmapnet: warning" not in done.stderr, done.stderr[-3000:]
    # nor a per-rank C++ notice: the direction head (loss weight 0 here) is the only part without gradient,
    # and DDP is told so, instead of searching for unused parameters each step and printing that it found none
    assert "find_unused_parameters" not in done.stderr and "reducer.cpp" not in done.stderr, done.stderr[-3000:]

    a = read_checkpoint(tmp_path / "one" / "checkpoint.pt")
    b = read_checkpoint(tmp_path / "two" / "checkpoint.pt")
    assert b["world_size"] == 2 and a["world_size"] == 1 and a["step"] == b["step"] == 2
    assert len(a["history"]) == len(b["history"]) == 1
    for ra, rb in zip(a["history"], b["history"]):
        assert ra["step"] == rb["step"]
        assert rb["train_loss"] == pytest.approx(ra["train_loss"], rel=2e-5)
        for key in ("val_miou", "val_iou_divider", "val_iou_boundary"):
            assert rb[key] == pytest.approx(ra[key], abs=2e-3), key
    # weights: Adam's first steps are +-lr whatever the gradient's size, so an element whose gradient is
    # ~0 (below float rounding) may step either way; such elements are rare, and the models compute the
    # same maps
    lr, moved, total = cfg.optim.lr, 0, 0
    for key, value in a["model"].items():
        if value.dtype.is_floating_point:
            moved += int(((value - b["model"][key]).abs() > 0.1 * lr).sum())
            total += value.numel()
        else:
            assert torch.equal(value, b["model"][key]), key
    assert moved <= 0.05 * total, (moved, total)
    from pmapnet.models import build_model

    dataset = MapDataset(caches.val)
    batch = torch.utils.data.default_collate([dataset[i] for i in range(len(dataset))])
    logits = []
    for payload in (a, b):
        model = build_model(cfg.model, dataset.grid)
        model.load_state_dict(payload["model"])
        with torch.no_grad():
            logits.append(model.eval()(batch)["seg"])
    print(
        "weights differing by > lr/10:",
        moved,
        "of",
        total,
        "max logit difference:",
        (logits[0] - logits[1]).abs().max(),
    )
    assert (logits[0] - logits[1]).abs().max() <= 1e-3 * logits[0].abs().max()
    assert len(b["rng"]) == 2  # both ranks' RNG states, for an exact resume
