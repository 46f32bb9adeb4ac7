"""The metrics history of a run: one row per epoch end and per validation (``train.val_every_epochs``,
``train.val_every_steps``; and one for a final partial epoch), ``metrics.csv``; and the per-step log,
``steps.csv`` (:class:`StepLog`).

Columns: ``epoch`` (1-based), ``step`` (optimizer steps so far), ``complete`` (1 at the end of the epoch,
0 for a validation within it or a final partial epoch), ``train_loss`` (mean loss of the epoch's steps
so far), ``val_miou``, ``val_iou_<class>`` (empty in an epoch-end row without validation),
``val_miou_<band>`` (forward-distance bands of sdprior's metrics, e.g. ``0-30``), ``lr``, ``seconds``
(training time of the epoch, without validation) and ``samples_per_s``. The ``val_*`` scores are those
of the run's final prediction (``"seg"``): the SD model's (``sd``), the refined one (S+H, ``refine``) or
the reconstruction of the masked GT (``mae-pretrain``). Extra columns, present when validation reports
them: ``val_miou_S`` and ``val_iou_S_<class>`` (a refine run's SD model alone, S, from the same forward);
``val_masked_miou`` and ``val_masked_iou_<class>`` (MAE pre-training: IoU over the pixels the mask zeroed
in that class's channel, :class:`pmapnet.scoring.MaskedAreaIoU`) and ``val_input_miou`` (the masked input
scored as a prediction: the baseline a reconstruction must beat).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from sdprior.atomicio import write_bytes_atomic
from sdprior.classes import CLASSES

from ..runs.checkpoint import TrainState
from ..runs.layout import METRICS, STEPS


def metrics_row(
    state: TrainState, metrics: dict[str, Any] | None, lr: float, complete: bool, batch_size: int
) -> dict[str, Any]:
    """The ``metrics.csv`` row of the epoch ``state`` is in, with validation ``metrics`` (see the module
    docstring); ``None``: a row without validation (its ``val_miou`` and ``val_iou_<class>`` are None)."""
    row: dict[str, Any] = {
        "epoch": state.epoch + 1,
        "step": state.step,
        "complete": int(complete),
        "train_loss": state.epoch_loss_sum / state.epoch_steps if state.epoch_steps else float("nan"),
    }
    if metrics is None:
        row.update({"val_miou": None, **{f"val_iou_{c}": None for c in CLASSES}})
        metrics = {}
    else:
        row["val_miou"] = _num(metrics.get("miou"))
        for c in CLASSES:
            row[f"val_iou_{c}"] = _num(metrics.get("iou", {}).get(c))
    for band, values in (metrics.get("iou_by_band") or {}).items():
        row[f"val_miou_{band}"] = _num(values.get("mean"))
    if "S" in metrics:  # refine: the SD model's own prediction
        row["val_miou_S"] = _num(metrics["S"].get("miou"))
        for c in CLASSES:
            row[f"val_iou_S_{c}"] = _num(metrics["S"].get("iou", {}).get(c))
    if "masked_area" in metrics:  # MAE pre-training: what it filled in, and the masked input's own score
        row["val_masked_miou"] = _num(metrics["masked_area"].get("miou"))
        for c in CLASSES:
            row[f"val_masked_iou_{c}"] = _num(metrics["masked_area"]["iou"].get(c))
        row["val_input_miou"] = _num(metrics["input"].get("miou"))
    row["lr"] = lr
    row["seconds"] = state.epoch_seconds
    row["samples_per_s"] = (
        state.epoch_steps * batch_size / state.epoch_seconds if state.epoch_seconds > 0 else float("nan")
    )
    return row


#: the extra ``val_*`` columns of each run kind (beyond ``val_miou``, ``val_iou_<class>``, the bands)
KIND_COLUMNS: dict[str, tuple[str, ...]] = {
    "refine": ("val_miou_S", *(f"val_iou_S_{c}" for c in CLASSES)),
    "mae-pretrain": ("val_masked_miou", *(f"val_masked_iou_{c}" for c in CLASSES), "val_input_miou"),
}


def metric_columns(kind: str, bands: tuple[str, ...]) -> tuple[str, ...]:
    """The ``metrics.csv`` columns a run of ``kind`` can rank its rows by (``train.best_metric``), with the
    forward-distance ``bands`` of its grid (``"0-30"`` ...)."""
    per_class = tuple(f"val_iou_{c}" for c in CLASSES)
    return ("train_loss", "val_miou", *per_class, *(f"val_miou_{b}" for b in bands), *KIND_COLUMNS.get(kind, ()))


def _num(value: Any) -> float:
    return float("nan") if value is None else float(value)


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """``RUN_DIR/metrics.csv`` from the history rows (atomic; union of columns in first-seen order, the
    widest row first, so a first row without validation does not move the ``val_*`` columns to the end)."""
    columns: list[str] = []
    for row in sorted(history, key=len, reverse=True):
        columns += [k for k in row if k not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: _csv_value(row.get(k)) for k in columns})
    write_bytes_atomic(run_dir / METRICS, buffer.getvalue().encode())


def _csv_value(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return "" if value is None else value


def read_metrics(run_dir: str | Path) -> list[dict[str, str]]:
    """The rows of a run's ``metrics.csv`` (strings)."""
    with open(Path(run_dir) / METRICS, newline="") as fh:
        return list(csv.DictReader(fh))


#: the columns of ``steps.csv``
STEP_COLUMNS = ("step", "epoch", "loss", "seg", "var", "dist", "direction", "grad_norm", "lr", "samples_per_s")


class StepLog:
    """``RUN_DIR/steps.csv``: every ``every`` optimizer steps one row — ``step``, ``epoch`` (1-based),
    ``loss`` (the global batch's, as ``metrics.csv`` averages it), its terms ``seg``, ``var``, ``dist``,
    ``direction`` (rank 0's batch share; empty when a term is off), ``grad_norm`` (before clipping),
    ``lr`` and ``samples_per_s`` (of the epoch so far) — to plot while a long epoch runs. Rows are
    appended and flushed as they come; a resume first drops the rows past its checkpoint's step (a
    killed run may have logged steps it never checkpointed), so the file is the run's exact history.
    ``tensorboard``: a :class:`pmapnet.engine.tensorboard.TensorBoardLog` given the same rows."""

    def __init__(self, run_dir: Path, every: int, resume_step: int | None, tensorboard: Any = None) -> None:
        self.path = run_dir / STEPS
        self.every = int(every)
        self.tensorboard = tensorboard  # a TensorBoardLog that gets the same rows (or None)
        self._fh: Any = None
        if self.every <= 0:
            return
        kept: list[str] = []
        if resume_step is not None and self.path.is_file():
            with open(self.path, newline="") as fh:
                reader = csv.reader(fh)
                header = next(reader, None)
                if header == list(STEP_COLUMNS):
                    kept = [",".join(r) for r in reader if r and r[0].isdigit() and int(r[0]) <= resume_step]
        write_bytes_atomic(self.path, ("\n".join([",".join(STEP_COLUMNS), *kept]) + "\n").encode())
        self._fh = open(self.path, "a", newline="")  # noqa: SIM115 - held open for the run's life

    def log(self, step: int, epoch: int, loss: float, terms: dict[str, float], grad_norm: float, lr: float,
            samples_per_s: float) -> None:  # fmt: skip
        """Append the row of ``step`` if it is one to log."""
        if self._fh is None or step % self.every:
            return
        values = {"step": step, "epoch": epoch, "loss": loss, **terms, "grad_norm": grad_norm, "lr": lr,
                  "samples_per_s": samples_per_s}  # fmt: skip
        self._fh.write(",".join(str(_csv_value(values.get(c))) for c in STEP_COLUMNS) + "\n")
        self._fh.flush()
        if self.tensorboard is not None:
            self.tensorboard.steps_row(step, values)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_steps(run_dir: str | Path) -> list[dict[str, str]]:
    """The rows of a run's ``steps.csv`` (strings)."""
    with open(Path(run_dir) / STEPS, newline="") as fh:
        return list(csv.DictReader(fh))
