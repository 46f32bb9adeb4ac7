"""Training you can trust: the mistakes that used to exit 0 with wrong or ignored output are refused
(concurrent runs into one directory, BEV features a source ignores, divergence, a resume on another
validation set, a damaged chunk, an SD prior that misses the map, --png-limit without --png), and faults
lose nothing (SIGTERM / SIGINT checkpoint the current step, a full disk is one line, a killed run's
leftovers are cleaned up)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import REPO, assert_no_leftovers, assert_one_line_error, quiet_train, run_pmapnet, tiny, tiny_caches  # noqa: E402

from pmapnet.config import to_toml  # noqa: E402
from pmapnet.engine.history import read_metrics  # noqa: E402
from pmapnet.errors import DivergedError, Interrupted  # noqa: E402
from pmapnet.runs.checkpoint import read_checkpoint  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    return tiny_caches(tmp_path_factory)


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("trust-config") / "tiny.toml"
    path.write_text(to_toml(tiny()))
    return path


def train_args(caches, config, out, *extra):
    return ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config, "--out", out,
            "--quiet", *extra]  # fmt: skip


def weights(run):
    return read_checkpoint(run / "checkpoint.pt")["model"]


def same_weights(a, b):
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def rows(run):
    """metrics.csv without its timing columns."""
    return [{k: v for k, v in row.items() if k not in ("seconds", "samples_per_s")} for row in read_metrics(run)]


# -- silent wrong results, now refused ----------------------------------------------------------------------


#: a BEV source whose first training forward waits until the file named by env HOLD_UNTIL exists: a run
#: that holds its directory for as long as a test needs
HOLDER = """
import os
import time

from pmapnet.models.bev.simulated import SimulatedObservation


class Holding(SimulatedObservation):
    def forward_with_extras(self, batch):
        release = os.environ.get("HOLD_UNTIL")
        while self.training and release and not os.path.exists(release):
            time.sleep(0.02)
        return super().forward_with_extras(batch)
"""


def test_two_trainings_into_one_directory_the_second_is_refused(caches, config, tmp_path):
    (tmp_path / "holder.py").write_text(textwrap.dedent(HOLDER))
    out, release = tmp_path / "run", tmp_path / "release"
    argv = [sys.executable, "-m", "pmapnet", *map(str, train_args(caches, config, out, "--max-steps", 2, "--bev",
            "holder:Holding"))]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{REPO}", "HOLD_UNTIL": str(release)}
    first = subprocess.Popen(argv, cwd=REPO, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while not (out / "run.json").exists() and time.monotonic() < deadline:  # the first is training
            time.sleep(0.02)
        second = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, env=env)
    finally:
        release.write_text("go")
    first_err = first.communicate(timeout=300)[1]
    assert first.returncode == 0, first_err
    assert_one_line_error(second.returncode, second.stderr, "is in use by another pmapnet training (process",
                          prog="pmapnet")  # fmt: skip
    assert read_metrics(out)[-1]["step"] == "2" and not (out / ".lock").exists()


def test_bev_features_a_source_would_ignore_are_refused(caches, config, tmp_path, capsys):
    out = tmp_path / "run"
    status, _, err = run_pmapnet(capsys, *train_args(caches, config, out, "--train-bev", tmp_path, "--max-steps", 1))
    assert_one_line_error(
        status, err, "--train-bev is given but the BEV source observed reads no cached", prog="pmapnet"
    )
    assert not out.exists()
    status, _, err = run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))
    assert status == 0, err
    status, _, err = run_pmapnet(capsys, "eval", "--run", out, "--cache", caches.val, "--bev-dir", tmp_path)
    assert_one_line_error(status, err, "--bev-dir is given but run", prog="pmapnet")


def test_a_diverging_loss_stops_before_any_checkpoint_and_keeps_the_last_good_one(caches, tmp_path, monkeypatch):
    import pmapnet.losses

    real = pmapnet.losses.PMapNetLoss.forward
    calls = {"n": 0}

    def nan_at_step_3(self, outputs, batch):
        calls["n"] += 1
        total, parts = real(self, outputs, batch)
        return (total * float("nan") if calls["n"] == 3 else total), parts

    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", nan_at_step_3)
    out = tmp_path / "run"
    cfg = tiny(**{"train.max_steps": 6, "train.epochs": 0, "train.checkpoint_every": 2})
    with pytest.raises(DivergedError, match=r"diverged at step 3: loss nan.*the last checkpoint \(step 2\) is kept"):
        quiet_train(caches.train, caches.val, out, config=cfg)
    kept = read_checkpoint(out / "checkpoint.pt")
    assert kept["step"] == 2 and all(bool(torch.isfinite(t).all()) for t in kept["model"].values())


def test_eval_and_predict_refuse_a_run_with_non_finite_weights(caches, config, tmp_path, capsys):
    out = tmp_path / "run"
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))[0] == 0
    payload = read_checkpoint(out / "checkpoint.pt")
    first = next(k for k, v in payload["model"].items() if v.is_floating_point() and k.startswith("post_bev."))
    payload["model"][first] = torch.full_like(payload["model"][first], float("nan"))
    torch.save(payload, out / "checkpoint.pt")
    status, _, err = run_pmapnet(capsys, "eval", "--run", out, "--cache", caches.val, "--fps-runs", 0, "--no-ap")
    assert_one_line_error(status, err, "seg output is not finite", prog="pmapnet")
    pred = tmp_path / "pred"
    status, _, err = run_pmapnet(capsys, "predict", "--run", out, "--cache", caches.val, "--out", pred)
    assert_one_line_error(status, err, "seg output is not finite", prog="pmapnet")
    assert not (pred / "pred.npy").exists()
    assert_no_leftovers(pred, "pred.npy", "predict.json")


def test_resume_on_another_validation_cache_is_refused_naming_both(caches, config, tmp_path, capsys):
    out = tmp_path / "run"
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))[0] == 0
    args = [str(a) for a in train_args(caches, config, out, "--max-steps", 2, "--resume")]
    args[args.index("--val-cache") + 1] = str(caches.train)
    status, _, err = run_pmapnet(capsys, *args)
    line = assert_one_line_error(status, err, "was validated on", "this validation cache", prog="pmapnet")
    assert str(caches.val.resolve()) in line and str(caches.train.resolve()) in line


def test_a_damaged_chunk_of_the_right_size_is_refused_unless_verification_is_skipped(caches, config, tmp_path, capsys):
    damaged = tmp_path / "val"
    shutil.copytree(caches.val, damaged)
    chunk = sorted(damaged.rglob("*.npy"))[0]
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0xFF  # same size, other content
    chunk.write_bytes(bytes(data))
    args = [str(a) for a in train_args(caches, config, tmp_path / "run", "--max-steps", 1)]
    args[args.index("--val-cache") + 1] = str(damaged)
    status, _, err = run_pmapnet(capsys, *args)
    assert_one_line_error(status, err, "validation cache", "is damaged", "sha256", prog="pmapnet")
    assert not (tmp_path / "run").exists()
    status, _, err = run_pmapnet(capsys, *args, "--no-verify")
    assert status == 0, err


def test_an_sd_prior_that_misses_the_map_is_refused(caches, config, tmp_path, capsys):
    out = tmp_path / "run"
    status, _, err = run_pmapnet(capsys, *train_args(caches, config, out, "--sd-noise-xy", 100000, "--max-steps", 1))
    assert_one_line_error(status, err, "the SD prior is empty in 100% of 16 training samples", "sd_noise_xy_m",
                          prog="pmapnet")  # fmt: skip
    assert not out.exists()
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))[0] == 0
    status, _, err = run_pmapnet(capsys, "eval", "--run", out, "--cache", caches.val, "--shift-m", "100000,0")
    assert_one_line_error(status, err, "the SD prior is empty in 100% of 8 evaluation samples", prog="pmapnet")
    status, out_text, err = run_pmapnet(capsys, "eval", "--run", out, "--cache", caches.val, "--shift-m", "1,0",
                                        "--fps-runs", 0, "--no-ap", "--json")  # fmt: skip
    assert status == 0 and json.loads(out_text)["sd_mode"] == "shifted", err


def test_png_limit_without_png_is_refused(caches, config, tmp_path, capsys):
    out = tmp_path / "run"
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))[0] == 0
    status, _, err = run_pmapnet(capsys, "predict", "--run", out, "--cache", caches.val, "--out", tmp_path / "p",
                                 "--png-limit", 2)  # fmt: skip
    assert_one_line_error(status, err, "--png-limit = 2 is given but png is not", prog="pmapnet")
    assert not (tmp_path / "p").exists()


# -- faults: nothing lost ----------------------------------------------------------------------------------

#: a BEV source that sends its own process a signal at a given forward call (env SIGNAL_AT, SIGNAL_NAME),
#: else the built-in simulation: a real process interrupted mid-epoch at an exact step
SIGNALLER = """
import os
import signal

from pmapnet.models.bev.simulated import SimulatedObservation


class Signalling(SimulatedObservation):
    calls = 0

    def forward_with_extras(self, batch):
        if self.training:
            Signalling.calls += 1
            if str(Signalling.calls) == os.environ.get("SIGNAL_AT"):
                os.kill(os.getpid(), getattr(signal, os.environ["SIGNAL_NAME"]))
        return super().forward_with_extras(batch)
"""


@pytest.fixture(scope="module")
def signaller(tmp_path_factory):
    root = tmp_path_factory.mktemp("signaller")
    (root / "signaller.py").write_text(textwrap.dedent(SIGNALLER))
    return root


def test_sigterm_mid_epoch_checkpoints_the_step_and_resume_equals_the_uninterrupted_run(
    caches, config, signaller, tmp_path
):
    name, code = "SIGTERM", 143

    def train(out, *extra, env=None):
        argv = [sys.executable, "-m", "pmapnet", *map(str, train_args(caches, config, out, "--bev",
                "signaller:Signalling", *extra))]  # fmt: skip
        environ = {**os.environ, "PYTHONPATH": f"{signaller}{os.pathsep}{REPO}", **(env or {})}
        return subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, env=environ)

    whole = train(tmp_path / "whole", "--max-steps", 7)
    assert whole.returncode == 0, whole.stderr
    cut = train(tmp_path / "cut", "--max-steps", 7, env={"SIGNAL_AT": "3", "SIGNAL_NAME": name})
    assert cut.returncode == code, cut.stderr
    lines = cut.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"pmapnet: stopped by {name} at step 3; checkpoint saved"), lines
    assert read_checkpoint(tmp_path / "cut" / "checkpoint.pt")["step"] == 3
    resumed = train(tmp_path / "cut", "--max-steps", 7, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert rows(tmp_path / "cut") == rows(tmp_path / "whole")
    assert same_weights(tmp_path / "cut", tmp_path / "whole")


def test_ctrl_c_mid_epoch_checkpoints_the_step_and_resume_equals_the_uninterrupted_run(
    caches, tmp_path, monkeypatch, capsys
):
    import signal

    import pmapnet.losses

    real = pmapnet.losses.PMapNetLoss.forward
    calls = {"n": 0}

    def ctrl_c_at_2(self, outputs, batch):
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return real(self, outputs, batch)

    cfg = tiny(**{"train.max_steps": 6, "train.epochs": 0})
    quiet_train(caches.train, caches.val, tmp_path / "whole", config=cfg)
    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", ctrl_c_at_2)
    before = signal.getsignal(signal.SIGINT)
    out = tmp_path / "cut"
    with pytest.raises(Interrupted, match="stopped by SIGINT at step 2") as info:
        quiet_train(caches.train, caches.val, out, config=cfg)
    assert info.value.signal_name == "SIGINT" and read_checkpoint(out / "checkpoint.pt")["step"] == 2
    assert signal.getsignal(signal.SIGINT) is before  # the handler is restored
    monkeypatch.setattr(pmapnet.losses.PMapNetLoss, "forward", real)
    quiet_train(caches.train, caches.val, out, config=cfg, resume=True)
    assert rows(out) == rows(tmp_path / "whole") and same_weights(out, tmp_path / "whole")


def test_a_directory_left_without_a_checkpoint_is_reused_and_stale_temporaries_are_removed(
    caches, config, tmp_path, capsys
):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.toml").write_text("# a run killed before its first checkpoint\n")
    (out / "run.json").write_text("{}")
    (out / ".checkpoint.pt.abc123.pt").write_bytes(b"half a checkpoint")
    status, _, err = run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))
    assert status == 0, err
    assert {p.name for p in out.iterdir()} == {"config.toml", "run.json", "checkpoint.pt", "metrics.csv", "steps.csv"}
    (out / ".checkpoint.pt.def456.pt").write_bytes(b"left by kill -9")
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 2, "--resume"))[0] == 0
    assert not (out / ".checkpoint.pt.def456.pt").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    status, _, err = run_pmapnet(capsys, *train_args(caches, config, other, "--max-steps", 1))
    assert_one_line_error(status, err, "exists and holds other files", prog="pmapnet")


def test_a_full_disk_while_checkpointing_is_one_line_and_keeps_the_previous_checkpoint(
    caches, config, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "run"
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))[0] == 0
    before = (out / "checkpoint.pt").read_bytes()

    def full(obj, f, *args, **kwargs):
        with open(f, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 64 vs 0: file write failed")

    monkeypatch.setattr(torch, "save", full)
    status, _, err = run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 2, "--resume"))
    assert_one_line_error(status, err, "cannot write", "checkpoint.pt", "file write failed", "MB free", prog="pmapnet")
    assert (out / "checkpoint.pt").read_bytes() == before
    assert_no_leftovers(out)


def test_predict_on_a_full_disk_is_one_line_not_a_sigbus(caches, config, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert run_pmapnet(capsys, *train_args(caches, config, out, "--max-steps", 1))[0] == 0

    def no_space(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", no_space)
    pred = tmp_path / "pred"
    status, _, err = run_pmapnet(capsys, "predict", "--run", out, "--cache", caches.val, "--out", pred)
    assert_one_line_error(status, err, "No space left on device", "MB free", prog="pmapnet")
    assert_no_leftovers(pred, "pred.npy", "predict.json")


def test_time_based_checkpoints(caches, tmp_path, monkeypatch):
    import pmapnet.engine.fit as fit_module

    written = []
    real = fit_module.write_checkpoint
    monkeypatch.setattr(
        fit_module, "write_checkpoint", lambda path, payload: (written.append(payload["step"]), real(path, payload))
    )
    cfg = tiny(**{"train.max_steps": 3, "train.epochs": 0, "train.checkpoint_minutes": 1e-9})
    quiet_train(caches.train, caches.val, tmp_path / "run", config=cfg)
    assert written[:3] == [1, 2, 3]  # every step is past the (tiny) period; then the end of the budget
    written.clear()
    quiet_train(caches.train, caches.val, tmp_path / "off", config=cfg.override({"train.checkpoint_minutes": 0}))
    assert written == [3]
    assert np.isfinite(float(read_metrics(tmp_path / "off")[-1]["train_loss"]))


def test_the_step_log_is_the_runs_exact_history_across_a_resume(caches, config, tmp_path, capsys):
    from pmapnet.engine.history import STEP_COLUMNS, read_steps

    out = tmp_path / "run"
    args = train_args(caches, config, out, "--max-steps", 6, "--set", "train.log_every=2")
    assert run_pmapnet(capsys, *args)[0] == 0
    logged = read_steps(out)
    assert [r["step"] for r in logged] == ["2", "4", "6"] and list(logged[0]) == list(STEP_COLUMNS)
    assert all(float(r["loss"]) > 0 and float(r["grad_norm"]) > 0 and r["seg"] for r in logged)
    assert logged[-1]["loss"] == f"{float(logged[-1]['loss']):.6g}"
    with (out / "steps.csv").open("a") as fh:  # a killed run logged a step it never checkpointed
        fh.write("8,2,99,1,1,1,1,1,0.0005,1\n")
    assert (
        run_pmapnet(
            capsys, *train_args(caches, config, out, "--max-steps", 8, "--set", "train.log_every=2", "--resume")
        )[0]
        == 0
    )
    resumed = read_steps(out)
    assert [r["step"] for r in resumed] == ["2", "4", "6", "8"] and resumed[-1]["loss"] != "99"
