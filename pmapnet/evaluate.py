"""Evaluation of a trained run: ``pmapnet eval`` (:func:`evaluate_run`) and the pieces ``predict`` shares
(:func:`load_run`, :func:`eval_dataset`, :func:`iter_outputs`).

The model's (B, 4, H, W) segmentation logits become the saved prediction form
(:func:`pmapnet.scoring.predictions`: soft-max probabilities, float16) and are scored by
:class:`sdprior.metrics.Evaluator` with its defaults — the evaluator ``sdprior eval-rasters`` runs — so
``pmapnet eval --json`` prints exactly the object ``sdprior eval-rasters pred.npy CACHE --json`` prints
for the ``pred.npy`` that ``pmapnet predict`` writes, plus ``fps`` and ``sd_mode``: IoU per class and
mIoU (pooled over the set), IoU by forward-distance band, vectorised Chamfer AP per class and threshold
and mAP. The prediction rule is sdprior's: arg-max over the 4 channels, background first.

``fps``: forward passes per second of the whole model (BEV source included) at batch 1 on the chosen
device, eval mode, no autograd: 3 warm-up passes on the first sample, then the median of ``fps_runs``
timed passes (``torch.cuda.synchronize`` around each on CUDA); ``1000 / median ms``.

``sd``: ``cached`` (the cache's SD rasters), ``none`` (SD input zeroed: how much the model relies on
the prior), ``shifted`` (the SD raster drawn again at every pose displaced by ``shift`` = (dx forward
m, dy left m, dyaw deg): how it copes with a misaligned prior).

What is scored depends on the run's kind (:mod:`pmapnet.runs.kinds`, ``run.json`` ``"kind"``):

- ``sd``: the SD-prior model; the result is the object above.
- ``refine`` (S+H, :class:`~pmapnet.models.RefinedPMapNet`): ONE pass over the cache scores both
  outputs of the same forward: ``"S"``, the SD branch's initial prediction (``sd_seg``, what
  :meth:`RefinedPMapNet.forward_sd` returns), and ``"S+H"``, the prediction refined by the HD prior
  (``seg``). The result is ``{"S": {...}, "S+H": {...}}``, each the object of an SD-only run. Their
  ``fps`` time different forwards: ``S`` batch-1 ``forward_sd`` (BEV source + SD model), ``S+H`` the
  whole refined model (SD model + MAE head). ``--sd none|shifted`` change the SD branch's input, so
  both S and S+H.
- ``mae-pretrain`` (:class:`~pmapnet.models.MAEPretrainer`): the reconstruction of masked ground truth.
  Each sample's GT map is masked as in pre-training's validation (the run's ``[mae.mask]``, drawn at
  the evaluation epoch, so every call masks alike) and the MAE's output is scored against the unmasked
  GT: the object above (``iou``, ``miou``, ``iou_by_band``, ``ap``, ``map``, ``fps`` of batch-1
  masking + MAE) plus ``kind``, ``mask`` (the mask configuration), ``masked_area`` (IoU per class
  and mean over the pixels that the mask zeroed in that class's channel only, and the masked
  fraction of each class channel) and ``input`` (``iou``, ``miou``, ``iou_by_band`` of the masked
  input itself scored as a prediction: the baseline that the reconstruction must beat). Such a run
  reads no SD input: an SD mode other than ``cached`` is refused.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from sdprior.errors import first_line
from sdprior.grid import EgoGrid

from . import registry
from .config import RunConfig
from .data import MapDataset, SDInput, ShardSampler, collate_batch, default_bev_dir, grid_text, open_cache
from .data.checks import check_sd_coverage, verify_caches
from .data.tokens import reads_tokens
from .devices import autocast, resolve_device
from .engine.validate import EVAL_EPOCH
from .errors import ConfigError, DataError, DivergedError, RunError
from .models.bev import bev_source_class
from .runs.kinds import KINDS, RunKind, open_run
from .runs.layout import CHECKPOINT, read_run_info

#: SD inputs of an evaluation
EVAL_SD_MODES = ("cached", "none", "shifted")


@dataclass
class LoadedRun:
    """A trained run, ready to predict: its configuration, the model (eval mode, on ``device``), its grid,
    its kind and the step of its checkpoint."""

    run_dir: Path
    config: RunConfig
    model: torch.nn.Module
    grid: EgoGrid
    device: torch.device
    step: int
    kind: RunKind
    checkpoint: Path | None = None

    def requires(self) -> tuple[str, ...]:
        """The batch keys the run's BEV source requires of the data (none for a kind that reads no BEV)."""
        source = getattr(getattr(self.model, "sd_model", self.model), "bev_source", None)
        return tuple(getattr(source, "requires", ()))


def load_run(
    run_dir: str | Path,
    device: str | torch.device = "auto",
    kinds: tuple[str, ...] | None = None,
    command: str = "this command",
    hint: str = "",
    checkpoint: str | Path | None = None,
) -> LoadedRun:
    """The model of a run directory's latest checkpoint, of any run kind (:class:`~pmapnet.errors.RunError`
    if unusable). ``kinds``: the run kinds the caller accepts (others are refused before the model is
    built, naming ``command``, with ``hint`` appended); None accepts all. ``checkpoint``: ``"last"`` (None,
    ``checkpoint.pt``), ``"best"`` (``best.pt``) or a checkpoint file of the run (a kept one)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory not found: {run_dir}")
    try:
        stored = open_run(run_dir, "run", checkpoint=checkpoint)
    except RunError as exc:
        if (run_dir / CHECKPOINT).is_file():  # a run, without the checkpoint asked for
            raise
        raise RunError(f"{exc}; train one with 'pmapnet train'") from None
    kind = KINDS[stored.kind]
    if kinds is not None and kind.name not in kinds:
        takes = " or ".join(f"'{KINDS[k].command}'" for k in kinds)
        raise RunError(f"{run_dir} is a {kind.name} run ('{kind.command}'); {command} takes a run of {takes}{hint}")
    dev = device if isinstance(device, torch.device) else resolve_device(device, key="device")
    _import_plugin(run_dir, stored.config)
    model: Any = kind.build(stored.config, stored.grid)  # every run model has set_epoch (pmapnet.runs.kinds)
    try:
        model.load_state_dict(stored.payload["model"])
    except RuntimeError as exc:
        raise RunError(f"{stored.checkpoint} does not fit its config.toml ({first_line(exc)[:160]})") from None
    model.to(dev).eval()
    model.set_epoch(EVAL_EPOCH)
    step = int(stored.payload.get("step", 0))
    return LoadedRun(run_dir, stored.config, model, stored.grid, dev, step, kind, stored.checkpoint)


def _import_plugin(run_dir: Path, cfg: RunConfig) -> None:
    """Import a run's plug-in BEV source (or a combination's plug-in parts), also from the directories of
    the files the run recorded for them."""
    if not registry.plugin_parts(cfg.model.bev_source):
        return
    recorded = read_run_info(run_dir).get("inputs", {}).get("bev_source", {})
    files = recorded.get("files") or [recorded.get("file")]
    bev_source_class(cfg.model.bev_source, tuple(os.path.dirname(f) for f in files if f))


def eval_dataset(
    run: LoadedRun,
    cache: str | Path,
    sd: str = "cached",
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    bev_dir: str | Path | None = None,
    require_gt: bool = True,
    verify: bool = True,
) -> MapDataset:
    """The dataset ``run`` is evaluated on: ``cache`` checked against the run (grid, SD channels; a kind
    that reads no SD input only needs the grid and ``gt``), its chunks against its manifest (``verify``),
    and the SD input's coverage (one that misses the map is refused, :func:`pmapnet.data.checks.check_sd_coverage`)."""
    if sd not in EVAL_SD_MODES:
        raise ConfigError(f"sd: unknown value {sd!r}; use one of: {', '.join(EVAL_SD_MODES)}", key="sd")
    if sd != "shifted" and any(shift):
        raise ConfigError(
            f"shift {tuple(shift)} is given but the SD input is {sd!r}; a shift applies to 'shifted'", key="shift"
        )
    if sd == "shifted" and not any(shift):
        raise ConfigError("sd 'shifted' needs a shift (dx m, dy m, dyaw deg), not (0, 0, 0)", key="sd")
    kind = run.kind
    if not kind.reads_sd and sd != "cached":
        raise DataError(f"SD input {sd!r}: run {run.run_dir} is an MAE pre-training run; it reads no SD input")
    why = "the metrics need it"
    if kind.needs_gt:
        require_gt, why = True, "the MAE pre-training run reconstructs it"
    elif "gt" in run.requires():
        require_gt, why = (
            True,
            f"the {run.config.model.bev_source} BEV source reads it (a simulation from the ground truth)",
        )
    data = open_cache(cache, "evaluation", require_gt=require_gt, why=why)
    if verify:
        verify_caches((data, "evaluation"))
    if data.grid != run.grid:
        raise DataError(
            f"cache {cache} is {grid_text(data.grid)}; run {run.run_dir} was trained on {grid_text(run.grid)}"
        )
    if kind.reads_sd:
        channels = int(data.array_info("sd").shape[0])
        if channels != run.config.model.sd_channels:
            raise DataError(
                f"cache {cache} has {channels} SD channels; run {run.run_dir} was trained with "
                f"{run.config.model.sd_channels}"
            )
    mode = {"cached": SDInput(), "none": SDInput("none"), "shifted": SDInput("shifted", shift=shift)}[sd]
    wants_bev = kind.reads_sd and "bev" in run.requires()
    if bev_dir is not None and not wants_bev:
        raise ConfigError(
            f"bev_dir is given but run {run.run_dir}'s BEV source ({run.config.model.bev_source}) reads no cached "
            "BEV features (they would be ignored)",
            key="bev_dir",
        )
    dataset = MapDataset(
        data,
        mode if kind.reads_sd else None,
        bev_dir=(bev_dir or default_bev_dir(data)) if wants_bev else None,
        bev_channels=run.config.model.bev_channels,
        require_gt=require_gt,
        role="evaluation",
        points=kind.reads_sd and "points" in run.requires(),
        max_points=run.config.data.max_points,
        points_seed=run.config.train.seed,
        cameras=run.config.model.camera.cameras if kind.reads_sd and "images" in run.requires() else None,
        image_size=run.config.model.camera.image_size,
        tokens=kind.reads_sd and reads_tokens(run.config.model),
        token_vocab=run.config.model.token_vocab,
    )
    if kind.reads_sd and sd == "shifted" and _uses_sd(run):
        check_sd_coverage(dataset, "evaluation", f"the shift {tuple(shift)} (dx m, dy m, dyaw deg)", EVAL_EPOCH)
    return dataset


def _uses_sd(run: LoadedRun) -> bool:
    return bool(getattr(getattr(run.model, "sd_model", run.model), "uses_sd", False))


def iter_outputs(
    run: LoadedRun, dataset: MapDataset, batch_size: int = 4, workers: int = 0
) -> Iterator[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]]:
    """(the batch on the CPU, the model outputs on the CPU as float32) in the cache's index order: one
    forward of the run's model per batch (a refine run's outputs hold both S, ``sd_seg``, and S+H, ``seg``)."""
    extra: dict[str, Any] = {"multiprocessing_context": "spawn"} if workers else {}
    loader = DataLoader(
        dataset,
        batch_sampler=ShardSampler(len(dataset), batch_size),
        num_workers=workers,
        collate_fn=collate_batch,
        generator=torch.Generator().manual_seed(0),
        **extra,
    )
    amp = run.config.train.amp
    with torch.no_grad():
        for batch in loader:
            on_device = {k: v.to(run.device) for k, v in batch.items()}
            with autocast(run.device, amp):
                outputs = run.model(on_device)
            outputs = {k: v.float().cpu() for k, v in outputs.items()}
            for key in ("seg", "sd_seg"):
                if key in outputs and not bool(torch.isfinite(outputs[key]).all()):
                    first = int(batch["index"][~torch.isfinite(outputs[key]).flatten(1).all(dim=1)][0])
                    raise DivergedError(
                        f"run {run.run_dir}'s {key} output is not finite (sample {first} of {dataset.cache.path}); "
                        "its weights have diverged: retrain from an earlier checkpoint"
                    )
            yield batch, outputs


def measure_fps(
    run: LoadedRun,
    dataset: MapDataset,
    runs: int = 20,
    warmup: int = 3,
    forward: Callable[[dict[str, torch.Tensor]], Any] | None = None,
) -> float | None:
    """Forward passes per second at batch 1 (see the module docstring); ``None`` when ``runs`` is 0.
    ``forward``: what is timed (default: the run's whole model, ``run.model(batch)``)."""
    if runs <= 0:
        return None
    fn = forward or run.model
    sample = {k: v.to(run.device) for k, v in collate_batch([dataset[0]]).items()}
    cuda = run.device.type == "cuda"
    times = []
    with torch.no_grad():
        for k in range(warmup + runs):
            if cuda:
                torch.cuda.synchronize(run.device)
            start = time.perf_counter()
            with autocast(run.device, run.config.train.amp):
                fn(sample)
            if cuda:
                torch.cuda.synchronize(run.device)
            if k >= warmup:
                times.append(time.perf_counter() - start)
    return 1.0 / statistics.median(times)


def evaluate_run(
    run_dir: str | Path,
    cache: str | Path,
    *,
    sd: str = "cached",
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    device: str = "auto",
    batch_size: int = 4,
    bev_dir: str | Path | None = None,
    fps_runs: int = 20,
    ap: bool = True,
    workers: int = 0,
    realism: bool = False,
    verify: bool = True,
    checkpoint: str | Path | None = None,
    vectors: bool = False,
    protocol: str = "maptr",
    vectorize: Any = None,
    vectors_out: str | Path | None = None,
) -> dict[str, Any]:
    """``pmapnet eval``: the ``sdprior eval-rasters --json`` object of the run's predictions on ``cache``
    plus ``fps`` (None when ``fps_runs`` is 0) and ``sd_mode`` (and ``sd_shift`` for ``shifted``).
    ``checkpoint``: which checkpoint of the run (:func:`load_run`; when given, the result records its
    path and step as ``checkpoint`` and ``step``).

    A refine run gives ``{"S": {...}, "S+H": {...}}`` (both from one pass); an MAE pre-training run the
    scores of its reconstruction of masked GT (see the module docstring). ``realism``: pass
    ``realism=True`` to sdprior's Evaluator (its result gains ``"realism"``). ``vectors``: also
    post-process the heads into vectors (:mod:`pmapnet.vectorize`, parameters ``vectorize``) and score
    them against the cache's ground-truth vectors under ``protocol`` (:func:`pmapnet.vectors.score_vectors`):
    the result (a refine run's ``"S+H"``) gains ``"vector"``; ``vectors_out``: also write the scored
    vectors there (GeoParquet, :func:`sdprior.vectors.write_vectors`; the result's ``"vector"`` names it as
    ``"file"``)."""
    run = load_run(run_dir, device, checkpoint=checkpoint)
    dataset = eval_dataset(run, cache, sd, shift, bev_dir, verify=verify)
    scores = run.kind.scores(run.grid, ap=ap, realism=realism)
    collector = None
    if vectors:
        from .vectors import eval_collector

        collector = eval_collector(run, dataset, protocol, vectorize)
    for batch, outputs in iter_outputs(run, dataset, batch_size, workers):
        scores.update(outputs, batch)
        if collector is not None:
            collector.update(outputs, batch)
    extra: dict[str, Any] = {"sd_mode": sd}
    if checkpoint is not None:
        extra.update(checkpoint=str(run.checkpoint), step=run.step)
    if sd == "shifted":
        extra["sd_shift"] = {"dx_m": shift[0], "dy_m": shift[1], "dyaw_deg": shift[2]}

    def fps(name: str) -> float | None:
        return measure_fps(run, dataset, fps_runs, forward=run.kind.timed_forward(run.model, name))

    result = run.kind.eval_result(scores.results(), fps, run, extra)
    if collector is not None:
        from .vectors import score_vectors

        result.get("S+H", result)["vector"] = score_vectors(collector, dataset.cache, protocol, out=vectors_out)
    return result
