"""What a run keeps and when it stops: best.pt by a chosen metric, the last K checkpoints and one per epoch,
early stopping, the learning-rate warm-up, validation every N steps, TensorBoard event files, and
``eval/predict --checkpoint best|last|PATH`` — all exact across ``--resume``."""

from __future__ import annotations

import json
import math
import os
import signal

import pytest

torch = pytest.importorskip("torch")

from conftest import assert_one_line_error, quiet_train, run_pmapnet, tiny  # noqa: E402

from pmapnet.config import RunConfig, to_toml  # noqa: E402
from pmapnet.engine.fit import fit  # noqa: E402
from pmapnet.engine.history import read_metrics, read_steps  # noqa: E402
from pmapnet.engine.retention import Watch  # noqa: E402
from pmapnet.engine.schedule import warmup_factor  # noqa: E402
from pmapnet.errors import ConfigError, Interrupted  # noqa: E402
from pmapnet.runs.checkpoint import read_checkpoint  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

#: 2 epochs of 4 steps (16 samples, batch 4); validation at steps 3 and 6 (every 3 steps) and at both
#: epoch ends (4, 8); best by the training loss (it changes at every row, unlike the tiny model's early
#: val mIoU); the last 2 rows kept, one checkpoint per epoch; a warm-up from 0.2 over 5 steps
KEEPING = {
    "train.epochs": 2,
    "train.val_every_steps": 3,
    "train.best_metric": "train_loss",
    "train.keep_last": 2,
    "train.keep_every_epoch": True,
    "train.log_every": 1,
    "optim.warmup_steps": 5,
    "optim.warmup_start_factor": 0.2,
    "train.tensorboard": True,  # tiny() turns it off for the other tests
}


def timeless(rows):
    """Rows without their timing columns (the only ones two equal runs may differ in)."""
    return [{k: v for k, v in row.items() if k not in ("seconds", "samples_per_s")} for row in rows]


def weights(path):
    return read_checkpoint(path)["model"]


def same_weights(a, b):
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def kept(run):
    return sorted(p.name for p in (run / "checkpoints").iterdir())


@pytest.fixture(scope="module")
def reference(caches, tmp_path_factory):
    """The uninterrupted run of :data:`KEEPING`."""
    out = tmp_path_factory.mktemp("keeping") / "run"
    result = quiet_train(caches.train, caches.val, out, config=tiny(**KEEPING))
    return out, result


# -- what is kept ---------------------------------------------------------------------------------------


def test_rows_at_every_validation_and_epoch_end_and_what_is_kept(reference):
    out, result = reference
    rows = read_metrics(out)
    assert [(r["epoch"], r["step"], r["complete"]) for r in rows] == [
        ("1", "3", "0"),
        ("1", "4", "1"),
        ("2", "6", "0"),
        ("2", "8", "1"),
    ]
    assert all(r["val_miou"] != "" for r in rows)
    # the last 2 rows by step, and every epoch's end
    assert kept(out) == ["epoch-001.pt", "epoch-002-step-0000006.pt", "epoch-002-step-0000008.pt", "epoch-002.pt"]
    assert read_checkpoint(out / "checkpoints" / "epoch-001.pt")["step"] == 4
    assert read_checkpoint(out / "checkpoints" / "epoch-002-step-0000006.pt")["step"] == 6
    # best.pt is the checkpoint of the row with the lowest training loss (the first such row)
    losses = [float(r["train_loss"]) for r in rows]
    best_row = rows[losses.index(min(losses))]
    best = read_checkpoint(out / "best.pt")
    assert best["step"] == int(best_row["step"]) and best["history"][-1]["step"] == best["step"]
    assert result.best == {
        "metric": "train_loss",
        "value": pytest.approx(min(losses), rel=1e-5),
        "step": int(best_row["step"]),
        "epoch": int(best_row["epoch"]),
    }
    assert same_weights(out / "checkpoint.pt", out / "checkpoints" / "epoch-002.pt")  # the last row's


def test_the_warm_up_scales_the_schedule_by_step(reference):
    out, _ = reference
    logged = {int(r["step"]): float(r["lr"]) for r in read_steps(out)}
    assert sorted(logged) == list(range(1, 9))
    for step, lr in logged.items():
        factor = 0.2 + 0.8 * step / 5 if step < 5 else 1.0
        assert lr == pytest.approx(5e-4 * factor, rel=1e-5), step
    # metrics.csv keeps StepLR's own rate; the saved optimiser holds it too (warm-up is not in the state)
    assert {float(r["lr"]) for r in read_metrics(out)} == {5e-4}
    assert read_checkpoint(out / "checkpoint.pt")["optimizer"]["param_groups"][0]["lr"] == 5e-4


def test_warmup_factor():
    assert [warmup_factor(k, 4) for k in (1, 2, 3, 4, 5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert [warmup_factor(k, 4, 0.5) for k in (1, 3, 4)] == [0.625, 0.875, 1.0]
    assert warmup_factor(1, 0) == 1.0


def test_interrupted_at_a_validation_step_then_resumed_equals_the_uninterrupted_run(
    reference, caches, tmp_path, monkeypatch
):
    """A SIGINT at step 3, a step due for validation: the checkpoint is written at once (no validation
    under a signal), and the resumed run validates step 3 first; its rows, steps, weights, best.pt, kept
    checkpoints and TensorBoard events are the uninterrupted run's."""
    import pmapnet.losses

    whole, _ = reference
    real = pmapnet.losses.PMapNetLoss.forward
    calls = {"n": 0}

    def ctrl_c_at_3(self, outputs, batch):
        calls["n"] += 1
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return real(self, outputs, batch)

    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", ctrl_c_at_3)
    out = tmp_path / "cut"
    with pytest.raises(Interrupted, match="stopped by SIGINT at step 3"):
        quiet_train(caches.train, caches.val, out, config=tiny(**KEEPING))
    assert read_checkpoint(out / "checkpoint.pt")["step"] == 3 and not (out / "metrics.csv").exists()
    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", real)
    resumed = quiet_train(caches.train, caches.val, out, config=tiny(**KEEPING), resume=True)
    assert len(resumed.losses) == 5
    assert timeless(read_metrics(out)) == timeless(read_metrics(whole))
    assert timeless(read_steps(out)) == timeless(read_steps(whole))
    assert same_weights(out / "checkpoint.pt", whole / "checkpoint.pt")
    assert read_checkpoint(out / "best.pt")["step"] == read_checkpoint(whole / "best.pt")["step"]
    assert same_weights(out / "best.pt", whole / "best.pt")
    assert kept(out) == kept(whole)
    if _tensorboard():
        assert _scalars(out, "steps/loss") == _scalars(whole, "steps/loss")  # no step twice
        assert [s for s, _ in _scalars(out, "metrics/val_miou")] == [3, 4, 6, 8]


def test_interrupted_at_the_last_step_of_the_budget_the_resume_writes_its_final_row(caches, tmp_path, monkeypatch):
    """A SIGINT at the budget's last step checkpoints it before its final (validated) row; the resumed run,
    with nothing left to train, writes that row instead of saying it is done."""
    import pmapnet.losses

    cfg = tiny(**{"train.max_steps": 3, "train.epochs": 0, "train.best_metric": "val_miou"})
    quiet_train(caches.train, caches.val, tmp_path / "whole", config=cfg)
    real = pmapnet.losses.PMapNetLoss.forward
    calls = {"n": 0}

    def ctrl_c_at_3(self, outputs, batch):
        calls["n"] += 1
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return real(self, outputs, batch)

    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", ctrl_c_at_3)
    out = tmp_path / "cut"
    with pytest.raises(Interrupted, match="at step 3"):
        quiet_train(caches.train, caches.val, out, config=cfg)
    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", real)
    done = quiet_train(caches.train, caches.val, out, config=cfg, resume=True)
    assert done.losses == [] and done.finished
    assert timeless(read_metrics(out)) == timeless(read_metrics(tmp_path / "whole"))
    assert read_checkpoint(out / "best.pt")["step"] == 3 and same_weights(
        out / "best.pt", tmp_path / "whole" / "best.pt"
    )


def test_a_resume_recovers_the_links_of_its_last_row(caches, tmp_path):
    """A run killed between writing checkpoint.pt and linking best.pt and the kept checkpoints of that row
    (simulated by removing them) gets them back on --resume, even when it has nothing left to train."""
    out = tmp_path / "run"
    cfg = tiny(**{**KEEPING, "train.epochs": 1, "optim.warmup_steps": 0, "optim.warmup_start_factor": 0.0})
    quiet_train(caches.train, caches.val, out, config=cfg)
    names = kept(out)
    assert names == ["epoch-001-step-0000003.pt", "epoch-001-step-0000004.pt", "epoch-001.pt"]
    assert read_checkpoint(out / "best.pt")["step"] == 4  # without warm-up the loss falls: the last row is best
    for path in (out / "best.pt", out / "checkpoints" / "epoch-001.pt", out / "checkpoints" / names[1]):
        path.unlink()
    done = quiet_train(caches.train, caches.val, out, config=cfg, resume=True)
    assert done.losses == [] and done.best is not None and done.best["step"] == 4
    assert kept(out) == names
    for path in (out / "best.pt", out / "checkpoints" / "epoch-001.pt", out / "checkpoints" / names[1]):
        assert os.path.samefile(path, out / "checkpoint.pt")  # hard links of the checkpoint of step 4


# -- early stopping -------------------------------------------------------------------------------------


def test_early_stopping_stops_at_the_right_validation_and_a_resume_says_it_finished(reference, caches, tmp_path):
    whole, _ = reference
    rows = read_metrics(whole)
    # a min_delta larger than any change of a tiny run's loss: the stop falls at the patience-th validation
    # whatever the trajectory (the rule's resets are pinned on known values by test_the_watch_of_known_metrics)
    patience, delta = 2, 1.0
    expected = None  # an independent replay of the rule on the uninterrupted run's rows
    reference_value, stale = None, 0
    for k, row in enumerate(rows):
        value = float(row["train_loss"])
        if reference_value is None or reference_value - value > delta:
            reference_value, stale = value, 0
        else:
            stale += 1
        if stale >= patience:
            expected = k
            break
    assert expected is not None and expected < len(rows) - 1, [r["train_loss"] for r in rows]
    config = tiny(**KEEPING, **{"train.early_stop_patience": patience, "train.early_stop_min_delta": delta})
    lines = []
    out = tmp_path / "run"
    result = fit(caches.train, caches.val, out, config=config, log=lines.append, progress=False)
    stop_step = int(rows[expected]["step"])
    assert result.step == stop_step and result.stopped and result.finished
    assert timeless(read_metrics(out)) == timeless(rows[: expected + 1])
    assert read_checkpoint(out / "checkpoint.pt")["step"] == stop_step  # the final checkpoint
    stops = [line for line in lines if "early stop" in line]
    assert len(stops) == 1 and f"at step {stop_step}" in stops[0] and "train_loss has not improved by more" in stops[0]
    lines.clear()
    again = fit(caches.train, caches.val, out, config=config, resume=True, log=lines.append, progress=False)
    assert again.losses == [] and again.step == stop_step and again.finished
    assert len(lines) == 1 and "is finished: early stopping ended it" in lines[0]


@pytest.mark.parametrize(
    ("goal", "delta", "values", "best", "stale"),
    [
        ("max", 0.0, [0.1, 0.3, 0.2, 0.3, 0.25], (0.3, 2), 3),  # a tie is no improvement
        ("max", 0.05, [0.1, 0.12, 0.14, 0.2], (0.2, 4), 0),  # 0.12, 0.14 are new bests, not > 0.05 better
        ("min", 0.0, [1.0, 0.8, 0.9, float("nan"), 0.7], (0.7, 5), 0),
        ("max", 0.0, [0.4, None, None, 0.3], (0.4, 1), 1),  # rows without validation do not count
    ],
)
def test_the_watch_of_known_metrics(goal, delta, values, best, stale):
    watch = Watch("val_miou", goal, delta, patience=3)
    improved = [watch.observe({"epoch": 1, "step": k + 1, "val_miou": v}) for k, v in enumerate(values)]
    assert (watch.best, watch.best_step) == best and watch.stale == stale and watch.stop == (stale >= 3)
    assert improved[0] is (values[0] is not None)
    rows = [{"epoch": 1, "step": k + 1, "val_miou": v} for k, v in enumerate(values)]
    cfg = RunConfig().train.replace(best_metric="val_miou", best_mode=goal, early_stop_patience=3,
                                    early_stop_min_delta=delta)  # fmt: skip
    replayed = Watch.replay(cfg, rows)
    assert replayed is not None and (replayed.best, replayed.best_step, replayed.stale) == (*best, stale)


# -- validation cadence, TensorBoard ----------------------------------------------------------------------


def test_validation_off_writes_epoch_rows_without_scores_and_no_event_files(caches, tmp_path):
    cfg = tiny(**{"train.epochs": 1, "train.val_every_epochs": 0, "train.tensorboard": False})
    lines = []
    fit(caches.train, caches.val, tmp_path / "run", config=cfg, log=lines.append, progress=False)
    (row,) = read_metrics(tmp_path / "run")
    assert row["complete"] == "1" and row["val_miou"] == "" and math.isfinite(float(row["train_loss"]))
    assert "not validated" in lines[0]
    assert not (tmp_path / "run" / "tb").exists() and not (tmp_path / "run" / "best.pt").exists()


def _tensorboard() -> bool:
    from pmapnet.engine.tensorboard import available

    return available()


def _scalars(run, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


def test_tensorboard_has_the_scalars_of_steps_and_metrics(reference):
    pytest.importorskip("tensorboard")
    out, _ = reference
    steps, rows = read_steps(out), read_metrics(out)
    for column in ("loss", "seg", "grad_norm", "lr"):
        assert _scalars(out, f"steps/{column}") == [
            (int(r["step"]), pytest.approx(float(r[column]), rel=1e-5)) for r in steps
        ], column
    for column in ("train_loss", "val_miou", "val_iou_boundary"):
        assert _scalars(out, f"metrics/{column}") == [
            (int(r["step"]), pytest.approx(float(r[column]), rel=1e-5)) for r in rows
        ], column


# -- choosing a checkpoint ------------------------------------------------------------------------------


def test_eval_and_predict_take_the_checkpoint_asked_for(reference, caches, tmp_path, capsys):
    out, _ = reference
    best_step = read_checkpoint(out / "best.pt")["step"]
    base = ["--run", out, "--cache", caches.val]
    for choice, step in (("best", best_step), ("last", 8), ("epoch-001.pt", 4), (out / "checkpoints" / "epoch-002-step-0000006.pt", 6)):  # fmt: skip
        status, stdout, err = run_pmapnet(
            capsys, "eval", *base, "--json", "--no-ap", "--fps-runs", 0, "--checkpoint", choice
        )
        assert status == 0, err
        result = json.loads(stdout)
        assert result["step"] == step and os.path.exists(result["checkpoint"]), choice
    status, _, err = run_pmapnet(capsys, "predict", *base, "--out", tmp_path / "pred", "--checkpoint", "best")
    assert status == 0, err
    assert json.loads((tmp_path / "pred" / "predict.json").read_text())["step"] == best_step
    status, _, err = run_pmapnet(capsys, "eval", *base, "--checkpoint", "epoch-009.pt")
    assert_one_line_error(status, err, "checkpoint not found: epoch-009.pt", "it has checkpoint.pt, best.pt",
                          prog="pmapnet")  # fmt: skip


def test_best_of_a_run_without_best_metric_is_one_line(caches, tmp_path, capsys):
    out = tmp_path / "run"
    quiet_train(caches.train, caches.val, out, config=tiny(**{"train.max_steps": 1, "train.epochs": 0}))
    status, _, err = run_pmapnet(capsys, "eval", "--run", out, "--cache", caches.val, "--checkpoint", "best")
    assert_one_line_error(status, err, "has no best.pt", "train.best_metric", prog="pmapnet")


# -- configuration mistakes ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("table", "fragment"),
    [
        ({"train": {"best_metric": "miou"}}, "train.best_metric 'miou' is not a metrics.csv column"),
        ({"train": {"early_stop_patience": 3}}, "train.early_stop_patience is set but train.best_metric is not"),
        ({"train": {"best_metric": "val_miou", "early_stop_min_delta": 0.1}}, "early_stop_min_delta is set but"),
        ({"train": {"best_metric": "val_miou", "val_every_epochs": 0}}, "but validation is off"),
        ({"train": {"best_mode": "maximum", "best_metric": "val_miou"}}, "train.best_mode: unknown value 'maximum'"),
        ({"train": {"keep_last": -1}}, "train.keep_last must be a non-negative integer"),
        ({"train": {"keep_lats": 2}}, "unknown config key train.keep_lats"),
        ({"train": {"tensorboard": 1}}, "train.tensorboard must be true or false"),
        ({"optim": {"warmup_start_factor": 0.1}}, "optim.warmup_start_factor is set but optim.warmup_steps is 0"),
        ({"optim": {"warmup_steps": 5, "warmup_start_factor": 1.0}}, "must be a number in [0, 1)"),
        ({"optim": {"warmup_stpes": 5}}, "unknown config key optim.warmup_stpes"),
    ],
)
def test_bad_keys_are_refused_naming_them(table, fragment):
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict(table, "cfg.toml")
    assert fragment in str(info.value) and "\n" not in str(info.value), info.value


def test_command_line_mistakes_are_one_line_and_leave_nothing(caches, tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text(to_toml(tiny(**{"train.max_steps": 2, "train.epochs": 0})))
    base = ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config, "--quiet"]
    for extra, fragments in (
        (["--best-metric", "val_miou_S"], ["train.best_metric (--best-metric) 'val_miou_S' is not a metrics.csv",
                                           "of a 'sd' run", "val_miou_0-12"]),
        (["--early-stop-patience", "2"], ["train.early_stop_patience (--early-stop-patience) is set but"]),
        (["--set", "train.keep_lst=2"], ["unknown config key train.keep_lst"]),
    ):  # fmt: skip
        out = tmp_path / "run"
        status, _, err = run_pmapnet(capsys, *base, "--out", out, *extra)
        assert_one_line_error(status, err, *fragments, prog="pmapnet")
        assert not out.exists()
