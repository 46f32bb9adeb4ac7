"""The checkpoint format (``checkpoint.pt``): what it holds, how it is written, read and resumed, and how
one run takes weights from another.

A checkpoint is a dict saved with ``torch.save`` and read with ``torch.load(..., weights_only=True)``:

- ``format`` = ``"pmapnet-checkpoint"``, ``version`` = 1, ``kind`` (the run kind), ``config`` (the run
  configuration as a dict), ``grid`` (the ego grid as a dict);
- ``model``: the run model's whole state dict (``mae.*`` in a pre-training run, ``sd_model.*`` and
  ``mae.*`` in a refine run, the PMapNet keys in an SD run); ``optimizer``, ``scheduler``: their state
  dicts; ``rng``: every rank's RNG states (torch, numpy, python, cuda); ``world_size``;
- the :class:`TrainState` fields: ``epoch``, ``batch_in_epoch``, ``step``, ``epoch_loss_sum``,
  ``epoch_steps``, ``epoch_seconds``, ``history`` (the metrics rows).

Written atomically (temporary file + rename) by rank 0 (:func:`write_checkpoint`), so ``--resume`` continues exactly where the run
stopped: its next step computes the loss the uninterrupted run computes at that step (bit for bit on
CPU, same world size).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import random
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sdprior.atomicio import atomic_path
from sdprior.errors import OutputError, first_line
from sdprior.grid import EgoGrid

from ..config import RunConfig
from ..data import grid_text
from ..errors import RunError
from .layout import CHECKPOINT, RUN_INFO, checkpoint_file, read_run_config, read_run_info

CHECKPOINT_FORMAT = "pmapnet-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class TrainState:
    """Where a run stands: epochs done, batches done in the current epoch, optimizer steps, the current
    epoch's loss sum / steps / seconds, and the metrics history (rows of ``metrics.csv``)."""

    epoch: int = 0
    batch_in_epoch: int = 0
    step: int = 0
    epoch_loss_sum: float = 0.0
    epoch_steps: int = 0
    epoch_seconds: float = 0.0
    history: list[dict[str, Any]] = field(default_factory=list)

    def start_epoch(self) -> None:
        """The next epoch begins."""
        self.epoch += 1
        self.batch_in_epoch = 0
        self.epoch_loss_sum, self.epoch_steps, self.epoch_seconds = 0.0, 0, 0.0


def software_versions() -> dict[str, str]:
    """The versions a run records in ``run.json``: pmapnet, sdprior, torch."""
    import sdprior

    from .._version import __version__

    return {"pmapnet": __version__, "sdprior": sdprior.__version__, "torch": torch.__version__}


def rng_state() -> dict[str, Any]:
    """This process's RNG states (torch, numpy, python; cuda when initialised), picklable for a checkpoint."""
    np_state: Any = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` saved."""
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_payload(
    model: Any,
    kind: str,
    cfg: RunConfig,
    state: TrainState | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    rng: list[dict[str, Any]] | None = None,
    world_size: int = 1,
) -> dict[str, Any]:
    """The checkpoint dict of ``model`` (a run model with ``.grid``) for a run of ``kind`` with ``cfg``;
    without optimizer / scheduler / rng the checkpoint can be evaluated but not resumed."""
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "config": cfg.to_dict(),
        "grid": model.grid.to_dict(),
        "model": model.state_dict(),
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        payload["scheduler"] = scheduler.state_dict()
    if rng is not None:
        payload["rng"] = rng
    payload["world_size"] = world_size
    payload.update(dataclasses.asdict(state or TrainState()))
    return payload


def write_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Save a checkpoint dict atomically; a full or read-only disk is a one-line OutputError (the
    temporary file removed, the previous checkpoint untouched)."""
    try:
        with atomic_path(path, suffix=".pt") as tmp:
            torch.save(payload, tmp)
    except RuntimeError as exc:  # torch's file writer reports ENOSPC / EROFS as a RuntimeError
        free = shutil.disk_usage(path.parent).free / 2**20 if path.parent.exists() else 0.0
        raise OutputError(f"cannot write {path}: {first_line(exc)} ({free:,.1f} MB free)") from None


def keep_copy(source: Path, target: Path) -> None:
    """Make ``target`` the checkpoint ``source`` is now (``best.pt``, a kept checkpoint), atomically: a hard
    link (no second copy on disk; ``source`` is later replaced by a rename, so the link keeps these bytes),
    or a copy where the filesystem has no hard links. A full or read-only disk is a one-line OutputError."""
    try:
        with atomic_path(target, suffix=".pt") as tmp:
            tmp.unlink()
            try:
                os.link(source, tmp)
            except OSError:  # no hard links here (e.g. some network filesystems): a real copy
                shutil.copyfile(source, tmp)
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` are one file (a kept checkpoint linked to ``checkpoint.pt``)."""
    with contextlib.suppress(OSError):
        return os.path.samefile(a, b)
    return False


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's contents (on the CPU); :class:`~pmapnet.errors.RunError` when unreadable."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise RunError(f"checkpoint not found: {path}") from None
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise RunError(f"{path} is not a readable pmapnet checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise RunError(f"{path} is not a pmapnet checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise RunError(f"{path}: checkpoint version {payload.get('version')} is not supported")
    if not isinstance(payload.get("grid"), dict):
        raise RunError(f"{path} records no grid")
    return payload


def resume_from(
    path: Path, model: nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, rank: int = 0, world_size: int = 1
) -> TrainState:
    """Load a checkpoint into ``model``, ``optimizer``, ``scheduler`` and the RNGs of process ``rank`` of
    ``world_size``; returns its :class:`TrainState`."""
    payload = read_checkpoint(path)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise RunError(f"{path} does not fit this model ({first_line(exc)[:200]})") from None
    if "optimizer" not in payload or "rng" not in payload:
        raise RunError(f"{path} holds weights only (no optimizer or RNG state); it cannot be resumed")
    optimizer.load_state_dict(payload["optimizer"])
    scheduler.load_state_dict(payload["scheduler"])
    rng = payload["rng"]
    if payload.get("world_size", 1) != world_size:
        warnings.warn(
            f"resuming a {payload.get('world_size')}-process run on {world_size} processes: the RNG streams "
            "differ from the uninterrupted run",
            stacklevel=2,
        )
    if rank < len(rng):
        set_rng_state(rng[rank])
    names = [f.name for f in dataclasses.fields(TrainState)]
    return TrainState(**{name: payload[name] for name in names})


# -- runs as sources of weights ---------------------------------------------------------------------------


@dataclass(frozen=True)
class StoredRun:
    """A run read from a run directory or a checkpoint file: its checkpoint path, kind, configuration,
    grid and checkpoint payload. In a directory the kind is ``run.json``'s and the configuration
    ``config.toml``'s (checked against the checkpoint's own copies); a bare checkpoint file carries both."""

    checkpoint: Path
    kind: str
    config: RunConfig
    grid: EgoGrid
    payload: dict[str, Any]


def read_stored_run(path: str | Path, what: str = "run", checkpoint: str | Path | None = None) -> StoredRun:
    """The run at ``path`` (a run directory or a ``checkpoint.pt``); one-line RunError when it is not
    one or is damaged (:func:`pmapnet.runs.kinds.open_run` also checks its kind). ``checkpoint``: which
    checkpoint of a run directory (:func:`pmapnet.runs.layout.checkpoint_file`: ``"last"``, ``"best"``
    or a file; default the latest, ``checkpoint.pt``)."""
    path = Path(path)
    if path.is_dir():
        if not (path / CHECKPOINT).is_file():
            raise RunError(f"{what} {path} is not a pmapnet run (no {CHECKPOINT})")
        ckpt = checkpoint_file(path, checkpoint)
        payload = read_checkpoint(ckpt)
        kind = str(read_run_info(path).get("kind", "sd"))
        if payload.get("kind", "sd") != kind:
            raise RunError(f"{path}: {RUN_INFO} says a {kind!r} run, its checkpoint a {payload.get('kind')!r} run")
        cfg = read_run_config(path)
    elif path.exists():
        ckpt = path
        payload = read_checkpoint(ckpt)
        kind = str(payload.get("kind", "sd"))
        cfg = RunConfig.from_dict(payload.get("config", {}), str(ckpt))
    else:
        raise RunError(f"{what} not found: {path}")
    return StoredRun(ckpt, kind, cfg, EgoGrid.from_dict(payload["grid"]), payload)


def check_grid(run: StoredRun, grid: EgoGrid, what: str) -> None:
    """The run was trained on ``grid`` (a one-line RunError otherwise)."""
    if run.grid != grid:
        raise RunError(
            f"{what} {run.checkpoint} was trained on {grid_text(run.grid)}; this run's caches are {grid_text(grid)} "
            "(train it on caches of this grid)"
        )


def substate(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The entries of a state dict under ``prefix`` (``"mae."``), the prefix removed."""
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def load_part(module: nn.Module, state: dict[str, Any], source: str | Path, what: str) -> None:
    """``module.load_state_dict(state)`` (strict), a mismatch as a one-line RunError naming ``source``."""
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        detail = " ".join(str(exc).split())[:240]
        raise RunError(
            f"the {what} of {source} does not fit this run's configuration ({detail}); train with the same "
            f"configuration as that run"
        ) from None
