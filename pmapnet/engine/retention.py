"""What a run keeps besides ``checkpoint.pt``, and when it stops early: the best row by
``train.best_metric`` (``best.pt``), the checkpoints of the last ``train.keep_last`` rows and of every
epoch's end (``checkpoints/``), and early stopping after ``train.early_stop_patience`` validations without
an improvement (:class:`Watch`, :class:`Keeper`).

Everything here is a function of the metrics history (the ``metrics.csv`` rows a checkpoint holds) and
the configuration, so a resumed run replays its history (:meth:`Watch.replay`) and knows exactly the
best value so far, its step and the validations since the last improvement, with no extra state in the
checkpoint. The kept files are hard links of the ``checkpoint.pt`` just written at the row
(:func:`pmapnet.runs.checkpoint.keep_copy`), written by rank 0 only, after it; a run killed in between
misses at most the links of its last row, which :meth:`Keeper.recover` makes again on ``--resume``.
Torch is used only through :mod:`pmapnet.runs.checkpoint`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdprior.metrics.defaults import DEFAULT_BANDS_M
from sdprior.metrics.iou import band_columns, parse_bands

from ..config import TrainConfig
from ..errors import ConfigError
from ..runs.checkpoint import keep_copy, same_file
from ..runs.layout import BEST, CHECKPOINT, SNAPSHOTS
from .history import metric_columns

#: a kept checkpoint of a row: ``epoch-EEE-step-SSSSSSS.pt`` (the last ``train.keep_last`` rows)
ROW_CHECKPOINT = re.compile(r"epoch-(\d+)-step-(\d+)\.pt")


def row_checkpoint_name(row: dict[str, Any]) -> str:
    """The name of the kept checkpoint of a ``metrics.csv`` row (its epoch and step)."""
    return f"epoch-{int(row['epoch']):03d}-step-{int(row['step']):07d}.pt"


def epoch_checkpoint_name(epoch: int) -> str:
    """The name of the kept checkpoint of the end of ``epoch`` (1-based; ``train.keep_every_epoch``)."""
    return f"epoch-{int(epoch):03d}.pt"


def check_best_metric(metric: str, kind: str, grid: Any) -> None:
    """``train.best_metric`` is a column that a ``kind`` run's ``metrics.csv`` has on ``grid`` (an
    :class:`sdprior.grid.EgoGrid`); one-line ConfigError otherwise, before any training. "" = off."""
    if not metric:
        return
    bands = tuple(band_columns(grid, parse_bands(DEFAULT_BANDS_M)))
    columns = metric_columns(kind, bands)
    if metric not in columns:
        raise ConfigError(
            f"train.best_metric {metric!r} is not a metrics.csv column of a {kind!r} run on this grid; use one "
            f"of: {', '.join(columns)}",
            key="train.best_metric",
        )


@dataclass
class Watch:
    """The watched metric (``train.best_metric``) over the rows seen so far: the best value (``best``, its
    ``best_step`` and ``best_epoch``; any strict improvement counts, for ``best.pt``), and for early
    stopping the reference value (improved by more than ``min_delta`` each time) and the validations since
    it last improved (``stale``). A row without the metric (an epoch end without validation) is not a
    validation; a NaN value (e.g. no class in the validation set) is one without improvement."""

    metric: str
    goal: str
    min_delta: float = 0.0
    patience: int = 0
    best: float | None = None
    best_step: int | None = None
    best_epoch: int | None = None
    reference: float | None = None
    stale: int = 0

    @classmethod
    def of(cls, train: TrainConfig) -> Watch | None:
        """The watch of a run's ``[train]`` table (None: no ``best_metric``)."""
        if not train.best_metric:
            return None
        return cls(train.best_metric, train.goal, train.early_stop_min_delta, train.early_stop_patience)

    def summary(self) -> dict[str, Any] | None:
        """The best row so far (``metric``, ``value``, ``step``, ``epoch``; None before the first)."""
        if self.best is None:
            return None
        return {"metric": self.metric, "value": self.best, "step": self.best_step, "epoch": self.best_epoch}

    @classmethod
    def replay(cls, train: TrainConfig, history: list[dict[str, Any]]) -> Watch | None:
        """The watch after the rows of ``history`` (a resumed run's exact state)."""
        watch = cls.of(train)
        if watch is not None:
            for row in history:
                watch.observe(row)
        return watch

    def _gain(self, value: float, than: float) -> float:
        return value - than if self.goal == "max" else than - value

    def observe(self, row: dict[str, Any]) -> bool:
        """Take a row into account; True when it is the new best (``best.pt`` becomes its checkpoint)."""
        value = row.get(self.metric)
        if value is None:
            return False
        value = float(value)
        if math.isnan(value):
            self.stale += 1
            return False
        if self.reference is None or self._gain(value, self.reference) > self.min_delta:
            self.reference, self.stale = value, 0
        else:
            self.stale += 1
        if self.best is not None and self._gain(value, self.best) <= 0:
            return False
        self.best, self.best_step, self.best_epoch = value, int(row["step"]), int(row["epoch"])
        return True

    @property
    def stop(self) -> bool:
        """Whether early stopping ends the run (``patience`` validations in a row without improvement)."""
        return self.patience > 0 and self.stale >= self.patience

    def describe_best(self) -> str:
        """``"val_miou 0.4123 at step 120 (epoch 3)"``, or that nothing was validated yet."""
        if self.best is None:
            return f"no {self.metric} yet"
        return f"best {self.metric} {self.best:.6g} at step {self.best_step} (epoch {self.best_epoch})"

    def reason(self) -> str:
        """Why early stopping ended the run (one clause)."""
        by = f" by more than {self.min_delta:g}" if self.min_delta else ""
        return (
            f"{self.metric} has not improved{by} in {self.stale} validations (train.early_stop_patience = "
            f"{self.patience}); {self.describe_best()}"
        )


class Keeper:
    """Writes what a run keeps at each ``metrics.csv`` row (rank 0; after ``checkpoint.pt``): ``best.pt``
    when the row is the new best, ``checkpoints/epoch-EEE-step-SSSSSSS.pt`` for the last ``keep_last``
    rows (older ones removed), ``checkpoints/epoch-EEE.pt`` at each epoch end with ``keep_every_epoch``."""

    def __init__(self, run_dir: Path, train: TrainConfig) -> None:
        self.run_dir = run_dir
        self.keep_last = train.keep_last
        self.every_epoch = train.keep_every_epoch

    def keep(self, row: dict[str, Any], best: bool) -> None:
        """Keep the checkpoint just written at ``row`` as the configuration asks."""
        source = self.run_dir / CHECKPOINT
        if best:
            keep_copy(source, self.run_dir / BEST)
        if self.keep_last:
            keep_copy(source, self.run_dir / SNAPSHOTS / row_checkpoint_name(row))
            self.prune()
        if self.every_epoch and row.get("complete"):
            keep_copy(source, self.run_dir / SNAPSHOTS / epoch_checkpoint_name(int(row["epoch"])))

    def prune(self) -> None:
        """Remove the row checkpoints beyond the last ``keep_last`` (by step)."""
        folder = self.run_dir / SNAPSHOTS
        rows = sorted(
            (int(m.group(2)), p) for p in folder.glob("epoch-*-step-*.pt") if (m := ROW_CHECKPOINT.fullmatch(p.name))
        )
        for _, path in rows[: max(0, len(rows) - self.keep_last)]:
            path.unlink(missing_ok=True)

    def recover(self, last_row: dict[str, Any] | None, step: int, watch: Watch | None) -> None:
        """On ``--resume``: make the links of the checkpoint's own row again if the run was killed between
        writing ``checkpoint.pt`` and linking them (``step``: the checkpoint's step)."""
        if last_row is None or int(last_row["step"]) != step:
            return
        source = self.run_dir / CHECKPOINT
        wanted = []
        if watch is not None and watch.best_step == step:
            wanted.append((self.run_dir / BEST, True))
        if self.keep_last:
            wanted.append((self.run_dir / SNAPSHOTS / row_checkpoint_name(last_row), False))
        if self.every_epoch and last_row.get("complete"):
            wanted.append((self.run_dir / SNAPSHOTS / epoch_checkpoint_name(int(last_row["epoch"])), False))
        for target, _ in wanted:
            if not same_file(source, target):
                keep_copy(source, target)
        if self.keep_last:
            self.prune()
