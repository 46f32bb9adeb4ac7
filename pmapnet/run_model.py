"""What a run trains: its kind, the model of each kind, and the weights one run takes from another.

Three kinds of run (``run.json`` ``"kind"``; a run without it is an ``sd`` run, as every run was before
the HD prior existed):

- ``sd`` (``pmapnet train``): :class:`~pmapnet.models.PMapNet`, the SD-prior model;
- ``mae-pretrain`` (``pmapnet pretrain-mae``): :class:`~pmapnet.models.MAEPretrainer`, the masked
  autoencoder of the HD prior with its masking, trained on ground truth alone;
- ``refine`` (``pmapnet train --refine MAE_RUN``): :class:`~pmapnet.models.RefinedPMapNet`, the SD model
  followed by the pre-trained MAE (S+H).

Every run model has ``.grid``, ``set_epoch(epoch)`` and ``forward(batch) -> dict`` with the head outputs
``"seg"``, ``"embedding"``, ``"direction"`` (for ``refine`` the refined ones, S+H; ``"sd_seg"``... are the
SD model's, S), so one training loop and one checkpoint format serve all three. A checkpoint's
``"model"`` is the run model's whole state dict: ``mae.*`` in a pre-training run, ``sd_model.*`` and
``mae.*`` in a refine run, the PMapNet keys in an SD run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sdprior.grid import EgoGrid

from .config import RunConfig
from .errors import RunError

#: run kinds: the SD-prior model, MAE pre-training, SD model + MAE refinement
RUN_KINDS: tuple[str, ...] = ("sd", "mae-pretrain", "refine")

#: the files of a run directory these functions read
RUN_INFO, CHECKPOINT = "run.json", "checkpoint.pt"

#: which ``pmapnet`` command makes each kind (for messages)
COMMANDS = {"sd": "pmapnet train", "mae-pretrain": "pmapnet pretrain-mae", "refine": "pmapnet train --refine"}


def config_kind(cfg: RunConfig, pretrain: bool = False) -> str:
    """The kind of run ``cfg`` trains: ``mae-pretrain`` when ``pretrain``, else ``refine`` when
    ``refine.mae_run`` is set, else ``sd``."""
    if pretrain:
        return "mae-pretrain"
    return "refine" if cfg.refine.enabled else "sd"


def build_run_model(cfg: RunConfig, grid: EgoGrid, kind: str) -> nn.Module:
    """The (freshly initialised, float32, CPU) model of a run of ``kind`` with configuration ``cfg``.

    ``sd``: ``build_model(cfg.model)``; ``mae-pretrain``: ``MAEPretrainer(build_mae(cfg.mae), cfg.mae.mask)``;
    ``refine``: ``RefinedPMapNet(build_model(cfg.model), build_mae(cfg.mae), cfg.refine.input,
    cfg.refine.freeze_sd)``. No weights are loaded here (see :func:`load_init_weights`)."""
    from .models import MAEPretrainer, RefinedPMapNet, build_mae, build_model

    if kind == "sd":
        return build_model(cfg.model, grid)
    if kind == "mae-pretrain":
        return MAEPretrainer(build_mae(cfg.mae, grid), cfg.mae.mask)
    if kind == "refine":
        return RefinedPMapNet(
            build_model(cfg.model, grid),
            build_mae(cfg.mae, grid),
            refine_input=cfg.refine.input,
            freeze_sd=cfg.refine.freeze_sd,
        )
    raise ValueError(f"unknown run kind {kind!r}; use one of {', '.join(RUN_KINDS)}")


def run_kind(run_dir: str | Path) -> str:
    """The kind of the run in ``run_dir``, from its ``run.json`` (``sd`` when it records none or has none)."""
    path = Path(run_dir) / RUN_INFO
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return "sd"
    kind = info.get("kind", "sd") if isinstance(info, dict) else "sd"
    if kind not in RUN_KINDS:
        raise RunError(f"{path}: unknown run kind {kind!r} (known: {', '.join(RUN_KINDS)})")
    return kind


def checkpoint_kind(payload: dict[str, Any]) -> str:
    """The kind of run a checkpoint belongs to (``"kind"``; ``sd`` for checkpoints that predate it)."""
    kind = payload.get("kind", "sd")
    return kind if kind in RUN_KINDS else "sd"


def _checkpoint_path(path: str | Path, what: str) -> Path:
    path = Path(path)
    if path.is_dir():
        if not (path / CHECKPOINT).is_file():
            raise RunError(f"{what} {path} is not a pmapnet run (no {CHECKPOINT})")
        return path / CHECKPOINT
    if not path.exists():
        raise RunError(f"{what} not found: {path}")
    return path


def _read(path: str | Path, what: str) -> tuple[Path, dict[str, Any]]:
    from .train import read_checkpoint

    ckpt = _checkpoint_path(path, what)
    return ckpt, read_checkpoint(ckpt)


def _grid_text(grid: EgoGrid) -> str:
    return f"{grid.range_x:g}x{grid.range_y:g} m @ {grid.resolution:g} m"


def _check_grid(payload: dict[str, Any], ckpt: Path, grid: EgoGrid | None, what: str) -> dict[str, Any]:
    saved = payload.get("grid")
    if not isinstance(saved, dict):
        raise RunError(f"{ckpt} records no grid")
    if grid is not None and EgoGrid.from_dict(saved) != grid:
        raise RunError(
            f"{what} {ckpt} was trained on {_grid_text(EgoGrid.from_dict(saved))}; this run's caches are "
            f"{_grid_text(grid)} (pre-train on caches of this grid)"
        )
    return saved


def _substate(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def mae_state_from(path: str | Path, grid: EgoGrid | None = None) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """(MAEConfig, grid dict, MapMAE state dict) of a ``pmapnet pretrain-mae`` run directory or checkpoint
    file. :class:`~pmapnet.errors.RunError` (one line) when it is not an MAE pre-training run, or when
    ``grid`` is given and the run was trained on another grid."""
    what = "MAE pre-training run"
    ckpt, payload = _read(path, what)
    kind = checkpoint_kind(payload)
    if kind != "mae-pretrain":
        raise RunError(
            f"{path} is not an MAE pre-training run (it is a {kind!r} run of '{COMMANDS[kind]}'); "
            "give --refine a run of 'pmapnet pretrain-mae'"
        )
    saved_grid = _check_grid(payload, ckpt, grid, what)
    cfg = RunConfig.from_dict(payload.get("config", {}), str(ckpt))
    state = _substate(payload["model"], "mae.")
    if not state:
        raise RunError(f"{ckpt} holds no MAE weights (no 'mae.' keys)")
    return cfg.mae, saved_grid, state


def sd_state_from(path: str | Path, grid: EgoGrid | None = None) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """(ModelConfig, grid dict, PMapNet state dict) of an SD run (``pmapnet train``) or of the SD part of a
    refine run, from its directory or checkpoint file (``--init-sd``); one-line RunError otherwise."""
    what = "SD run"
    ckpt, payload = _read(path, what)
    kind = checkpoint_kind(payload)
    if kind == "mae-pretrain":
        raise RunError(f"{path} is an MAE pre-training run; --init-sd takes a run of 'pmapnet train' (an SD model)")
    saved_grid = _check_grid(payload, ckpt, grid, what)
    cfg = RunConfig.from_dict(payload.get("config", {}), str(ckpt))
    state = payload["model"] if kind == "sd" else _substate(payload["model"], "sd_model.")
    return cfg.model, saved_grid, state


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


def load_init_weights(model: nn.Module, cfg: RunConfig, kind: str) -> None:
    """A fresh refine run's initial weights: the MAE from ``refine.mae_run``, the SD model from
    ``refine.init_sd`` when set (other kinds: nothing to load)."""
    if kind != "refine":
        return
    grid = model.grid  # type: ignore[attr-defined]
    _, _, mae_state = mae_state_from(cfg.refine.mae_run, grid)
    load_part(model.mae, mae_state, cfg.refine.mae_run, "MAE")  # type: ignore[arg-type]
    if cfg.refine.init_sd:
        _, _, sd_state = sd_state_from(cfg.refine.init_sd, grid)
        load_part(model.sd_model, sd_state, cfg.refine.init_sd, "SD model")  # type: ignore[arg-type]
