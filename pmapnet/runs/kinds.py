"""Run kinds: one :class:`RunKind` object per kind of run, owning everything that differs between them —
which model it trains, which tables its configuration writes, what it reads from the caches, the weights
a fresh run takes from other runs, what validation and ``pmapnet eval`` score, the columns it adds to
``metrics.csv``, what ``pmapnet predict`` writes, and its default directory name.

- ``sd`` (``pmapnet train``): :class:`~pmapnet.models.PMapNet`, the SD-prior model;
- ``mae-pretrain`` (``pmapnet pretrain-mae``): :class:`~pmapnet.models.MAEPretrainer`, the masked
  autoencoder of the HD prior with its masking, trained on ground truth alone;
- ``refine`` (``pmapnet train --refine MAE_RUN``): :class:`~pmapnet.models.RefinedPMapNet`, the SD model
  followed by the pre-trained MAE (S+H).

Every run model has ``.grid``, ``set_epoch(epoch)`` and ``forward(batch) -> dict`` with the head outputs
``"seg"``, ``"embedding"``, ``"direction"`` (for ``refine`` the refined ones, S+H; ``"sd_seg"``... are the
SD model's, S), so one training loop and one checkpoint format serve all of them. A new kind is one new
:class:`RunKind` subclass registered in :data:`KINDS`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from torch import nn

from sdprior.classes import CLASSES
from sdprior.grid import EgoGrid

from ..config import RunConfig
from ..errors import RunError
from ..scoring import MaskedAreaIoU, MaskedAreaScore, MaskedInputScore, PredictionScore, Scores, evaluator
from .checkpoint import StoredRun, check_grid, load_part, read_stored_run, substate


class RunKind:
    """What differs between kinds of run (see the module docstring); the base is the ``sd`` kind's behaviour
    where one is natural."""

    #: the kind's name (``run.json`` ``"kind"``)
    name: ClassVar[str] = ""
    #: the command that trains it (for messages)
    command: ClassVar[str] = ""
    #: whether the configuration selects it (``sd`` / ``refine``: by ``refine.mae_run``); other kinds are asked for
    by_config: ClassVar[bool] = True
    #: whether its datasets carry the SD input
    reads_sd: ClassVar[bool] = True
    #: whether its caches need ground truth whatever the BEV source (pre-training learns from it)
    needs_gt: ClassVar[bool] = False
    #: the config tables its ``config.toml`` always writes beyond the base ones
    sections: ClassVar[tuple[str, ...]] = ()
    #: the config tables it uses (a resume compares these only)
    tables: ClassVar[tuple[str, ...]] = ("model", "loss", "data", "optim", "train")
    #: what ``pmapnet predict`` writes: (file name, output key of its segmentation logits, what it is)
    predicts: ClassVar[tuple[tuple[str, str, str], ...]] = ()

    def build(self, cfg: RunConfig, grid: EgoGrid, bev_source: nn.Module | None = None) -> nn.Module:
        """The (freshly initialised, float32, CPU) model; no weights are loaded here (see :meth:`init_weights`)."""
        raise NotImplementedError

    def prepare(self, cfg: RunConfig, grid: EgoGrid) -> RunConfig:
        """A fresh run's configuration after what it adopts from its inputs (checked before anything is written)."""
        return cfg

    def init_weights(self, model: nn.Module, cfg: RunConfig) -> None:
        """A fresh run's initial weights from other runs (default: none)."""

    def default_name(self, cfg: RunConfig) -> str:
        """The default run directory name (without the time stamp)."""
        return f"{cfg.model.fusion}-{cfg.model.bev_source}".replace(":", "-")

    def scores(self, grid: EgoGrid, ap: bool = False, realism: bool = False) -> Scores:
        """What validation and ``pmapnet eval`` score: ``""`` is the run's final prediction."""
        return Scores({"": PredictionScore("seg", evaluator(grid, ap, realism))})

    def metrics(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        """Validation metrics (the ``""`` result, plus the kind's extras) from :meth:`scores` results."""
        return dict(results[""])

    def eval_result(
        self, results: dict[str, dict[str, Any]], fps: Callable[[str], float | None], run: Any, extra: dict[str, Any]
    ) -> dict[str, Any]:
        """``pmapnet eval``'s object from :meth:`scores` results; ``fps(name)`` times the forward of a result;
        ``extra``: what the evaluation adds to each result (its SD input)."""
        return {**results[""], "fps": fps(""), **extra}

    def timed_forward(self, model: nn.Module, name: str) -> Callable[[dict[str, Any]], Any]:
        """What ``fps(name)`` times: the whole model by default."""
        return model


def _columns(prefix: str, metrics: dict[str, Any]) -> dict[str, Any]:
    out = {f"val_{prefix}miou": metrics.get("miou")}
    for c in CLASSES:
        out[f"val_{prefix}iou_{c}"] = (metrics.get("iou") or {}).get(c)
    return out


class SDKind(RunKind):
    name = "sd"
    command = "pmapnet train"
    predicts = (("pred.npy", "seg", ""),)

    def build(self, cfg: RunConfig, grid: EgoGrid, bev_source: nn.Module | None = None) -> nn.Module:
        from ..models import build_model

        return build_model(cfg.model, grid, bev_source)  # type: ignore[arg-type]


class MAEPretrainKind(RunKind):
    name = "mae-pretrain"
    command = "pmapnet pretrain-mae"
    by_config = False
    reads_sd = False
    needs_gt = True
    sections = ("mae",)
    tables = ("loss", "data", "optim", "train", "mae")
    predicts = ()

    def build(self, cfg: RunConfig, grid: EgoGrid, bev_source: nn.Module | None = None) -> nn.Module:
        from ..models import MAEPretrainer, build_mae

        if bev_source is not None:
            raise RunError("an MAE pre-training run reads no BEV features; it takes no BEV source")
        return MAEPretrainer(build_mae(cfg.mae, grid), cfg.mae.mask)

    def default_name(self, cfg: RunConfig) -> str:
        return f"mae-{cfg.mae.mask.mode}"

    def scores(self, grid: EgoGrid, ap: bool = False, realism: bool = False) -> Scores:
        return Scores(
            {
                "": PredictionScore("seg", evaluator(grid, ap, realism)),
                "masked_area": MaskedAreaScore(MaskedAreaIoU()),
                "input": MaskedInputScore(evaluator(grid)),
            }
        )

    def metrics(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        return {**results[""], "masked_area": results["masked_area"], "input": results["input"]}

    def eval_result(
        self, results: dict[str, dict[str, Any]], fps: Callable[[str], float | None], run: Any, extra: dict[str, Any]
    ) -> dict[str, Any]:
        result = dict(results[""])
        result["fps"] = fps("")
        result["sd_mode"] = "cached"  # it reads no SD input
        result["kind"] = self.name
        result["mask"] = {k: v for k, v in run.model.mask_cfg.to_dict().items() if v is not None}
        result["masked_area"] = results["masked_area"]
        result["input"] = {k: results["input"][k] for k in ("iou", "miou", "iou_by_band")}
        return result


class RefineKind(RunKind):
    name = "refine"
    command = "pmapnet train --refine"
    sections = ("mae", "refine")
    tables = ("model", "loss", "data", "optim", "train", "mae", "refine")
    #: the two results: name -> the output key of its segmentation logits
    HEADS: ClassVar[dict[str, str]] = {"S": "sd_seg", "S+H": "seg"}
    predicts = (
        ("pred.npy", "seg", "S+H: refined by the HD prior"),
        ("pred_S.npy", "sd_seg", "S: the SD branch's initial prediction"),
    )

    def build(self, cfg: RunConfig, grid: EgoGrid, bev_source: nn.Module | None = None) -> nn.Module:
        from ..models import RefinedPMapNet, build_mae, build_model

        return RefinedPMapNet(
            build_model(cfg.model, grid, bev_source),  # type: ignore[arg-type]
            build_mae(cfg.mae, grid),
            refine_input=cfg.refine.input,
            freeze_sd=cfg.refine.freeze_sd,
        )

    def default_name(self, cfg: RunConfig) -> str:
        return "refine-" + super().default_name(cfg)

    def prepare(self, cfg: RunConfig, grid: EgoGrid) -> RunConfig:
        """Check the MAE run (and the SD run of ``init_sd``) now and adopt the MAE's architecture (its
        ``[mae]``: the weights fix it); the paths are recorded absolute."""
        mae_run = open_run(cfg.refine.mae_run, "MAE pre-training run", ("mae-pretrain",), grid)
        changes: dict[str, Any] = {
            "mae": mae_run.config.mae.to_dict(),
            "refine.mae_run": os.path.abspath(cfg.refine.mae_run),
        }
        if cfg.refine.init_sd:
            open_run(cfg.refine.init_sd, "SD run", ("sd", "refine"), grid)
            changes["refine.init_sd"] = os.path.abspath(cfg.refine.init_sd)
        elif cfg.refine.freeze_sd:
            warnings.warn(
                "refine.freeze_sd without refine.init_sd: the SD model stays at its random initialisation",
                stacklevel=3,
            )
        return cfg.override(changes, "refine")

    def init_weights(self, model: nn.Module, cfg: RunConfig) -> None:
        """The MAE from ``refine.mae_run``, the SD model from ``refine.init_sd`` when set."""
        grid: EgoGrid = model.grid  # type: ignore[assignment]
        mae_run = open_run(cfg.refine.mae_run, "MAE pre-training run", ("mae-pretrain",), grid)
        load_part(model.mae, mae_weights(mae_run), cfg.refine.mae_run, "MAE")  # type: ignore[arg-type]
        if cfg.refine.init_sd:
            sd_run = open_run(cfg.refine.init_sd, "SD run", ("sd", "refine"), grid)
            load_part(model.sd_model, sd_weights(sd_run), cfg.refine.init_sd, "SD model")  # type: ignore[arg-type]

    def scores(self, grid: EgoGrid, ap: bool = False, realism: bool = False) -> Scores:
        return Scores({name: PredictionScore(key, evaluator(grid, ap, realism)) for name, key in self.HEADS.items()})

    def metrics(self, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        return {**results["S+H"], "S": results["S"]}

    def eval_result(
        self, results: dict[str, dict[str, Any]], fps: Callable[[str], float | None], run: Any, extra: dict[str, Any]
    ) -> dict[str, Any]:
        return {name: {**results[name], "fps": fps(name), **extra} for name in self.HEADS}

    def timed_forward(self, model: nn.Module, name: str) -> Callable[[dict[str, Any]], Any]:
        return model.forward_sd if name == "S" else model  # type: ignore[return-value]


#: the run kinds by name
KINDS: dict[str, RunKind] = {kind.name: kind for kind in (SDKind(), MAEPretrainKind(), RefineKind())}


def get_kind(name: str, source: str = "") -> RunKind:
    """The :class:`RunKind` called ``name`` (one-line RunError naming ``source`` and the known kinds otherwise)."""
    kind = KINDS.get(name)
    if kind is None:
        where = f"{source}: " if source else ""
        raise RunError(f"{where}unknown run kind {name!r} (known: {', '.join(KINDS)})")
    return kind


def kind_of(cfg: RunConfig, requested: str | None = None) -> RunKind:
    """The kind of run ``cfg`` trains: ``requested`` when it is a kind asked for by name (``mae-pretrain``);
    otherwise the configuration's: ``refine`` when ``refine.mae_run`` is set, else ``sd`` (a ``requested``
    ``sd`` or ``refine`` must agree with it)."""
    if requested is not None and not get_kind(requested).by_config:
        return KINDS[requested]
    kind = KINDS["refine"] if cfg.refine.enabled else KINDS["sd"]
    if requested is not None and requested != kind.name:
        raise RunError(f"the configuration trains a {kind.name!r} run, not a {requested!r} run")
    return kind


def open_run(
    path: str | Path,
    what: str,
    accepted: tuple[str, ...] | None = None,
    grid: EgoGrid | None = None,
    checkpoint: str | Path | None = None,
) -> StoredRun:
    """The run at ``path`` (directory or checkpoint file) of one of the ``accepted`` kinds, trained on
    ``grid`` when given; one-line RunError otherwise. ``checkpoint``: which checkpoint of a run directory
    (``"last"``, the default; ``"best"``; a file: :func:`pmapnet.runs.layout.checkpoint_file`)."""
    run = read_stored_run(path, what, checkpoint)
    kind = get_kind(run.kind, str(run.checkpoint))
    if accepted is not None and run.kind not in accepted:
        takes = " or ".join(f"'{KINDS[k].command}'" for k in accepted)
        raise RunError(f"{path} is a {run.kind!r} run of '{kind.command}'; the {what} must be a run of {takes}")
    if grid is not None:
        check_grid(run, grid, what)
    return run


def mae_weights(run: StoredRun) -> dict[str, Any]:
    """The MapMAE state dict of an MAE pre-training run."""
    state = substate(run.payload["model"], "mae.")
    if not state:
        raise RunError(f"{run.checkpoint} holds no MAE weights (no 'mae.' keys)")
    return state


def sd_weights(run: StoredRun) -> dict[str, Any]:
    """The PMapNet state dict of an SD run, or of the SD part of a refine run."""
    return run.payload["model"] if run.kind == "sd" else substate(run.payload["model"], "sd_model.")
