"""TensorBoard event files of a run (``RUN_DIR/tb/``, ``train.tensorboard``): the scalars of ``steps.csv``
as ``steps/<column>`` and those of ``metrics.csv`` as ``metrics/<column>``, each at its optimiser step,
written with :class:`torch.utils.tensorboard.SummaryWriter` (it needs the ``tensorboard`` package:
``pip install 'sdprior[tensorboard]'``; without it, or with ``train.tensorboard = false``, nothing is
written). ``tensorboard --logdir RUN_DIR/tb`` shows them.

A resumed run purges the events past its checkpoint's step (a killed run may have logged steps it never
checkpointed), so the event files show the run's exact history, as ``steps.csv`` does; a fresh run
starts with no old event files. Rank 0 only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..runs.layout import TENSORBOARD

#: ``metrics.csv`` columns that are not scalars to plot
_NOT_SCALARS = ("epoch", "step", "complete")


def available() -> bool:
    """Whether TensorBoard event files can be written (the ``tensorboard`` package is importable)."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        return False
    return True


class TensorBoardLog:
    """The event files of a run; a no-op when ``enabled`` is false or tensorboard is not installed.
    ``resume_step``: the step of the checkpoint a resumed run continues from (None: a fresh run)."""

    def __init__(self, run_dir: Path, enabled: bool, resume_step: int | None) -> None:
        self._writer: Any = None
        if not enabled or not available():
            return
        from torch.utils.tensorboard import SummaryWriter

        folder = run_dir / TENSORBOARD
        if resume_step is None and folder.is_dir():  # a fresh run in a directory a failed run left
            for old in folder.glob("events.out.tfevents.*"):
                old.unlink(missing_ok=True)
        purge = None if resume_step is None else resume_step + 1
        self._writer = SummaryWriter(log_dir=str(folder), purge_step=purge, flush_secs=30)

    @property
    def enabled(self) -> bool:
        """Whether events are written."""
        return self._writer is not None

    def steps_row(self, step: int, values: dict[str, Any]) -> None:
        """The scalars of a ``steps.csv`` row (``step`` and ``epoch`` are not plotted)."""
        self._scalars("steps", step, {k: v for k, v in values.items() if k not in ("step", "epoch")})

    def metrics_row(self, row: dict[str, Any]) -> None:
        """The scalars of a ``metrics.csv`` row (empty ``val_*`` of a row without validation left out)."""
        self._scalars("metrics", int(row["step"]), {k: v for k, v in row.items() if k not in _NOT_SCALARS})
        if self._writer is not None:
            self._writer.flush()

    def _scalars(self, prefix: str, step: int, values: dict[str, Any]) -> None:
        if self._writer is None:
            return
        for name, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                self._writer.add_scalar(f"{prefix}/{name}", float(value), step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
