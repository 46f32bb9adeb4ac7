"""Training: :func:`train` runs ``pmapnet train`` and :func:`pretrain_mae` ``pmapnet pretrain-mae`` (one
process, or one rank of a ``torchrun`` job).

One loop trains the three kinds of run (:mod:`pmapnet.run_model`): ``sd`` (the SD-prior model),
``mae-pretrain`` (the HD prior's masked autoencoder on ground truth alone: the caches need ``gt``, no
SD raster is read; the loss compares the reconstruction of the masked map with the whole GT) and
``refine`` (``train.refine.mae_run`` set: the SD model followed by the pre-trained MAE, the loss on
the refined output, as P-MapNet's fine-tuning; only a fresh run reads the MAE run, and the SD run of
``refine.init_sd``). Everything below holds for all three.

What a run is (P-MapNet's recipe, train.py of jike5/P-MapNet, unless stated): Adam (lr 5e-4, weight
decay 1e-7), StepLR stepped once per epoch (the reference hard-codes step 3, gamma 0.1; here
``optim.step_size`` / ``optim.gamma``), gradient-norm clipping at 5, the losses of
:mod:`pmapnet.losses`; float32 on CPU, bfloat16 autocast on CUDA (``train.amp``).

Order and seeding: epoch ``e`` visits the training samples in a permutation drawn from
``torch.Generator`` seeded with ``train.seed + e`` (as ``DistributedSampler`` does); global batch ``k``
is its samples ``[k·B, (k+1)·B)`` (the last incomplete batch is dropped); with ``W`` processes rank
``r`` takes the elements ``r, r+W, ...`` of each global batch (B/W each; ``B`` must divide by ``W``), and
batch norm is synchronised (:mod:`pmapnet.distributed`), so a W-process run computes what one process
computes up to float rounding. (``DistributedSampler`` itself is not used: it pads the epoch with
repeated samples when W does not divide N, which one process never sees.) Model initialisation,
dropout and Python/numpy RNGs are seeded from ``train.seed``; per-sample randomness (online SD noise,
the observed-BEV simulation, SD dropout) is seeded by (seed, epoch, sample index) and so independent of
batching, workers and processes. Dropout draws are per process: with dropout > 0 a W-process run is a
different (equally valid) random draw than a one-process run.

Checkpoints (``checkpoint.pt``, replaced atomically) are written at the end of every epoch, every
``train.checkpoint_every`` steps and when the budget ends; they hold the model, optimizer, scheduler,
every rank's RNG states, the epoch, the step, the position within the epoch and the metrics history,
so ``--resume`` continues exactly where the run stopped: its next step computes the loss the
uninterrupted run computes at that step (bit for bit on CPU, same world size).

Run directory layout::

    RUN_DIR/config.toml     the resolved run configuration (``pmapnet train --config`` reads it)
    RUN_DIR/run.json        inputs: caches (path, grid, SD channels, sample digest), world size, versions
    RUN_DIR/checkpoint.pt   the latest checkpoint (``torch.load(..., weights_only=True)`` reads it)
    RUN_DIR/metrics.csv     one row per epoch (and one for a final partial epoch)

``metrics.csv`` columns: ``epoch`` (1-based), ``step`` (optimizer steps so far), ``complete`` (1 when
the epoch ran to its end), ``train_loss`` (mean loss of the epoch's steps), ``val_miou``,
``val_iou_<class>``, ``val_miou_<band>`` (forward-distance bands of sdprior's metrics, e.g. ``0-30``),
``lr``, ``seconds`` (training time of the epoch, without validation) and ``samples_per_s``. The
``val_*`` scores are those of the run's ``"seg"`` output: the SD model's prediction (``sd``), the
refined one (S+H, ``refine``) or the reconstruction of the masked GT (``mae-pretrain``). Extra
columns: ``refine`` runs ``val_miou_S`` and ``val_iou_S_<class>`` (the SD model's own prediction, S,
of the same forward); ``mae-pretrain`` runs ``val_masked_miou`` and ``val_masked_iou_<class>`` (IoU
over the pixels the mask zeroed in that class's channel: what the MAE had to fill in; see
:class:`MaskedAreaIoU`) and ``val_input_miou`` (the masked input itself scored as a prediction, the
baseline a reconstruction must beat).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import random
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Sampler

from sdprior.atomicio import atomic_path, write_bytes_atomic, write_json_atomic
from sdprior.classes import CLASSES

from . import __version__
from . import distributed as ddp
from .config import RunConfig, load_config, read_toml, to_toml
from .data import MapDataset, SDInput, check_compatible, open_cache
from .errors import ConfigError, DataError, RunError
from .run_model import COMMANDS, build_run_model, config_kind, load_init_weights, run_kind

if TYPE_CHECKING:
    from sdprior.cache import CacheDataset

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.toml"
RUN_INFO = "run.json"
METRICS = "metrics.csv"
CHECKPOINT_FORMAT = "pmapnet-checkpoint"
CHECKPOINT_VERSION = 1

#: the epoch the per-sample simulation (observed BEV source) is drawn with in validation, ``pmapnet eval``
#: and ``predict``: one fixed draw, the same in every epoch's validation, that no training epoch uses
EVAL_EPOCH = 1 << 20

#: config keys a ``--resume`` may change (they do not change what is computed, or extend the budget)
RESUMABLE_KEYS = frozenset(
    {
        "train.epochs",
        "train.max_steps",
        "train.workers",
        "train.threads",
        "train.device",
        "train.checkpoint_every",
        "train.val_batch_size",
    }
)


# -- sampling ----------------------------------------------------------------------------------------------


class GlobalBatchSampler(Sampler[list[tuple[int, int]]]):
    """This rank's share of each global batch of an epoch, as ``(epoch, index)`` keys of
    :class:`~pmapnet.data.MapDataset` (see the module docstring for the order)."""

    def __init__(self, n: int, batch_size: int, world_size: int = 1, rank: int = 0, seed: int = 0) -> None:
        if batch_size % world_size:
            raise ConfigError(
                f"train.batch_size {batch_size} is the global batch; it must be a multiple of the "
                f"{world_size} processes"
            )
        if n < batch_size:
            raise DataError(f"the training cache has {n} samples, fewer than one batch of {batch_size}")
        self.n, self.batch_size, self.world_size, self.rank, self.seed = n, batch_size, world_size, rank, seed
        self.epoch, self.skip = 0, 0

    @property
    def batches_per_epoch(self) -> int:
        return self.n // self.batch_size

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Epoch to draw, and the global batches at its start to leave out (already trained)."""
        self.epoch, self.skip = int(epoch), int(skip)

    def order(self, epoch: int) -> list[int]:
        g = torch.Generator()
        g.manual_seed(self.seed + epoch)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        order = self.order(self.epoch)
        for k in range(self.skip, self.batches_per_epoch):
            batch = order[k * self.batch_size : (k + 1) * self.batch_size]
            yield [(self.epoch, i) for i in batch[self.rank :: self.world_size]]

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch - self.skip)


class ShardSampler(Sampler[list[int]]):
    """Validation: rank ``r`` takes samples ``r, r+W, ...`` in batches (every sample once over the ranks)."""

    def __init__(self, n: int, batch_size: int, world_size: int = 1, rank: int = 0) -> None:
        self.indices = list(range(rank, n, world_size))
        self.batch_size = batch_size

    def __iter__(self) -> Iterator[list[int]]:
        for start in range(0, len(self.indices), self.batch_size):
            yield self.indices[start : start + self.batch_size]

    def __len__(self) -> int:
        return -(-len(self.indices) // self.batch_size)


def _worker_init(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(dataset: MapDataset, batch_sampler: Sampler, workers: int, seed: int, pin: bool) -> DataLoader:
    """A DataLoader over ``dataset`` with its own seeded generator (it never draws from the global RNG)
    and, with workers, persistent ``spawn`` workers (OpenCV, used to draw online SD rasters, may deadlock
    in forked children)."""
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs.update(multiprocessing_context="spawn", persistent_workers=True, worker_init_fn=_worker_init)
    return DataLoader(
        dataset,
        batch_sampler=batch_sampler,
        num_workers=workers,
        pin_memory=pin,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )


# -- configuration ------------------------------------------------------------------------------------------


def resolve_config(
    out: Path | None, config_path: str | Path | None, overrides: Mapping[str, Any], resume: bool
) -> RunConfig:
    """The run configuration: defaults < ``config_path`` < ``overrides`` (dotted keys); with ``resume``
    the run's own ``config.toml`` < the overrides that :data:`RESUMABLE_KEYS` allow."""
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if not resume:
        base = load_config(config_path) if config_path is not None else RunConfig()
        return base.override(overrides)
    if config_path is not None:
        raise ConfigError("--config cannot be combined with --resume: a run continues with its own config.toml")
    assert out is not None
    saved = RunConfig.from_dict(read_toml(out / CONFIG), str(out / CONFIG))
    current = saved.to_dict()
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        if key not in RESUMABLE_KEYS and current.get(section, {}).get(name) != value:
            raise ConfigError(
                f"run {out} was trained with {key} = {current.get(section, {}).get(name)!r}; --resume continues "
                f"it as it was (drop the flag setting {key}, or start a new run with another --out)"
            )
    return saved.override(overrides)


def _device(cfg: RunConfig, ctx_local_rank: int) -> torch.device:
    wanted = cfg.train.device
    if wanted == "auto":
        wanted = "cuda" if torch.cuda.is_available() else "cpu"
    if wanted == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda: no CUDA device is available (use --device cpu)")
        return torch.device("cuda", ctx_local_rank)
    return torch.device("cpu")


# -- the run ----------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """What :func:`train` did: the run directory, steps done, the loss of each step this call ran
    (global-batch mean, in order), and the metrics history (all rows of ``metrics.csv``)."""

    run_dir: Path
    step: int
    epoch: int
    losses: list[float] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    samples_per_s: float = float("nan")
    finished: bool = False


@dataclass
class _State:
    epoch: int = 0
    batch_in_epoch: int = 0
    step: int = 0
    epoch_loss_sum: float = 0.0
    epoch_steps: int = 0
    epoch_seconds: float = 0.0
    history: list[dict[str, Any]] = field(default_factory=list)


def train(
    train_cache: str | Path,
    val_cache: str | Path,
    out: str | Path,
    *,
    config: RunConfig | str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    resume: bool = False,
    train_bev_dir: str | Path | None = None,
    val_bev_dir: str | Path | None = None,
    quiet: bool = False,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train (or ``resume``) the run in ``out`` on ``train_cache``, validating on ``val_cache`` every epoch.

    ``config``: a :class:`RunConfig` or a TOML path (``None``: defaults); ``overrides``: dotted keys over
    it (``{"model.fusion": "none"}``). ``train_bev_dir`` / ``val_bev_dir``: cached BEV features of the
    ``cached`` BEV source (default ``<cache>/bev``). ``progress``: a tqdm bar on stderr (``None``: when
    stderr is a terminal and not ``quiet``); ``log`` gets the one-line epoch summaries (default stderr,
    silent when ``quiet``). Every input is checked before anything is written; a run that fails before
    its first checkpoint leaves no run directory behind.

    With ``refine.mae_run`` set (``--refine``) this is a ``refine`` run (S+H): the SD model of
    ``[model]`` followed by the MAE of that pre-training run (whose ``[mae]`` the run adopts; the grids
    must match), optionally initialised from the SD run ``refine.init_sd``.
    """
    return _train(
        train_cache,
        val_cache,
        out,
        pretrain=False,
        config=config,
        overrides=overrides,
        resume=resume,
        bev_dirs=(train_bev_dir, val_bev_dir),
        quiet=quiet,
        progress=progress,
        log=log,
    )


def pretrain_mae(
    train_cache: str | Path,
    val_cache: str | Path,
    out: str | Path,
    *,
    config: RunConfig | str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    resume: bool = False,
    quiet: bool = False,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Pre-train (or ``resume``) the HD prior's masked autoencoder (``[mae]``, masking ``[mae.mask]``) in
    ``out``: self-supervised on the caches' ground truth alone (``gt``; ``instances`` / ``directions``
    feed the embedding / direction losses when the cache has them; SD rasters are never read, a cache
    need not hold them). Same losses, optimiser, checkpoints, resume, DDP and progress as :func:`train`
    (whose arguments these are); validation scores the reconstruction (see the module docstring)."""
    return _train(
        train_cache,
        val_cache,
        out,
        pretrain=True,
        config=config,
        overrides=overrides,
        resume=resume,
        bev_dirs=(None, None),
        quiet=quiet,
        progress=progress,
        log=log,
    )


def _train(
    train_cache: str | Path,
    val_cache: str | Path,
    out: str | Path,
    *,
    pretrain: bool,
    config: RunConfig | str | Path | None,
    overrides: Mapping[str, Any] | None,
    resume: bool,
    bev_dirs: tuple[str | Path | None, str | Path | None],
    quiet: bool,
    progress: bool | None,
    log: Callable[[str], None] | None,
) -> TrainResult:
    out = Path(out)
    overrides = dict(overrides or {})
    if resume:
        _check_resumable(out)
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RunError(f"run directory {out} exists; pass --resume to continue it, or choose another --out")
    if isinstance(config, RunConfig):
        if resume:
            raise ConfigError("a config cannot be given with resume: a run continues with its own config.toml")
        cfg = config.override(overrides)
    else:
        cfg = resolve_config(out, config, overrides, resume)
    kind = config_kind(cfg, pretrain)
    if resume and run_kind(out) != kind:
        saved = run_kind(out)
        raise RunError(f"run {out} is a {saved!r} run; continue it with '{COMMANDS[saved]} ... --resume'")
    if pretrain:
        _check_mask(cfg)

    train_data = _open(train_cache, "training", pretrain)
    val_data = _open(val_cache, "validation", pretrain)
    if pretrain:
        _check_same_grid(train_data, val_data)
    else:
        check_compatible(train_data, val_data)
    grid = train_data.grid
    if cfg.data.range_m is not None and tuple(cfg.data.range_m) != grid.range_m:
        raise DataError(
            f"the config is for a {cfg.data.range_m[0]:g}x{cfg.data.range_m[1]:g} m range; the caches are "
            f"{grid.range_x:g}x{grid.range_y:g} m (set data.range_m, or use caches of that range)"
        )
    if cfg.data.resolution is not None and cfg.data.resolution != grid.resolution:
        raise DataError(
            f"the config is for {cfg.data.resolution:g} m/px; the caches are {grid.resolution:g} m/px "
            "(set data.resolution, or use caches of that resolution)"
        )
    if not pretrain:
        sd_channels = int(train_data.array_info("sd").shape[0])
        if cfg.model.sd_channels != sd_channels:
            if resume:
                raise DataError(f"run {out} has {cfg.model.sd_channels} SD channels; these caches have {sd_channels}")
            cfg = cfg.override({"model.sd_channels": sd_channels}, "caches")
    if kind == "refine" and not resume:
        cfg = _adopt_refine_sources(cfg, grid)

    if pretrain:
        train_ds = MapDataset(train_data, sd=None)
        val_ds = MapDataset(val_data, sd=None, role="validation")
    else:
        cached_bev = cfg.model.bev_source == "cached"
        train_bev_dir, val_bev_dir = bev_dirs
        sd_train = (
            SDInput("noise", cfg.data.sd_noise_xy_m, cfg.data.sd_noise_yaw_deg, cfg.train.seed)
            if cfg.data.online_noise
            else SDInput()
        )
        train_ds = MapDataset(
            train_data,
            sd_train,
            bev_dir=(train_bev_dir or "default") if cached_bev else None,
            bev_channels=cfg.model.bev_channels,
        )
        val_ds = MapDataset(
            val_data,
            bev_dir=(val_bev_dir or "default") if cached_bev else None,
            bev_channels=cfg.model.bev_channels,
        )
    inputs = {"train_cache": train_ds.describe(), "val_cache": val_ds.describe()}
    if resume:
        _check_same_inputs(out, inputs)

    ctx = ddp.init("cuda" if _device(cfg, 0).type == "cuda" else "cpu")
    try:
        return _run(cfg, kind, train_ds, val_ds, out, resume, inputs, ctx, quiet, progress, log)
    finally:
        ddp.shutdown(ctx)


def _open(path: str | Path, role: str, pretrain: bool) -> CacheDataset:
    """A cache for ``role``; for pre-training without its SD rasters (never read; a cache may lack them)."""
    cache = open_cache(path, role, why="MAE pre-training learns from it" if pretrain else "")
    if pretrain:
        from sdprior.cache import CacheDataset

        cache = CacheDataset(cache.path, arrays=[a for a in cache.available if a != "sd"], copy=False)
    return cache


def _check_same_grid(a: CacheDataset, b: CacheDataset) -> None:
    if a.grid != b.grid:
        raise DataError(
            f"the training and validation caches differ in grid: {_grid_text(a.grid)} ({a.path}) vs "
            f"{_grid_text(b.grid)} ({b.path}); build both with the same --range and --res"
        )


def _grid_text(grid: Any) -> str:
    return f"{grid.range_x:g}x{grid.range_y:g} m @ {grid.resolution:g} m"


def _check_mask(cfg: RunConfig) -> None:
    """A fixed ratio applies to the random mask only (the grid mask is 0.5 by construction, none masks nothing)."""
    mask = cfg.mae.mask
    if mask.ratio is not None and mask.mode != "random":
        raise ConfigError(
            f"mae.mask.ratio (--ratio) = {mask.ratio:g} is set but mae.mask.mode is {mask.mode!r}: a fixed ratio "
            "applies to the random mask only (grid masks half the patches, none masks nothing)"
        )


def _adopt_refine_sources(cfg: RunConfig, grid: Any) -> RunConfig:
    """A fresh refine run: check the MAE run (and the SD run of ``init_sd``) now, before anything is
    written, and take the MAE's architecture from its run (absolute paths are recorded)."""
    from .run_model import mae_state_from, sd_state_from

    mae_cfg, _, _ = mae_state_from(cfg.refine.mae_run, grid)
    changes: dict[str, Any] = {"mae": mae_cfg.to_dict(), "refine.mae_run": os.path.abspath(cfg.refine.mae_run)}
    if cfg.refine.init_sd:
        sd_state_from(cfg.refine.init_sd, grid)
        changes["refine.init_sd"] = os.path.abspath(cfg.refine.init_sd)
    elif cfg.refine.freeze_sd:
        warnings.warn(
            "refine.freeze_sd (--freeze-sd) without refine.init_sd (--init-sd): the SD model stays at its "
            "random initialisation",
            stacklevel=3,
        )
    return cfg.override(changes, "refine")


def _check_resumable(out: Path) -> None:
    if not (out / CHECKPOINT).is_file():
        what = "does not exist" if not out.exists() else f"has no {CHECKPOINT}"
        raise RunError(f"nothing to resume: run directory {out} {what}")
    if not (out / CONFIG).is_file():
        raise RunError(f"run directory {out} has no {CONFIG}; it cannot be resumed")


def _check_same_inputs(out: Path, inputs: dict[str, Any]) -> None:
    try:
        saved = json.loads((out / RUN_INFO).read_text())
    except (OSError, ValueError):
        return
    before = saved.get("inputs", {}).get("train_cache", {})
    now = inputs["train_cache"]
    if before.get("samples_sha256") and before.get("samples_sha256") != now.get("samples_sha256"):
        raise DataError(
            f"run {out} was trained on another training cache ({before.get('path')}); resume with the same --train-cache"
        )


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _run(
    cfg: RunConfig,
    kind: str,
    train_ds: MapDataset,
    val_ds: MapDataset,
    out: Path,
    resume: bool,
    inputs: dict[str, Any],
    ctx: ddp.DistContext,
    quiet: bool,
    progress: bool | None,
    log: Callable[[str], None] | None,
) -> TrainResult:
    from .losses import PMapNetLoss

    device = _device(cfg, ctx.local_rank)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    say = log if log is not None else (lambda line: print(line, file=sys.stderr, flush=True))
    if quiet or not ctx.is_main:
        say = _silent
    show_bar = (progress if progress is not None else (not quiet and sys.stderr.isatty())) and ctx.is_main

    _seed_everything(cfg.train.seed)
    model: Any = build_run_model(cfg, train_ds.grid, kind)
    if not resume:
        load_init_weights(model, cfg, kind)  # refine: the pre-trained MAE (and the SD run of init_sd)
    model = ddp.sync_batchnorm(model.to(device), ctx)
    loss_fn = PMapNetLoss(cfg.loss).to(device)
    trained = [p for p in model.parameters() if p.requires_grad]  # refine.freeze_sd: the MAE head only
    optimizer = torch.optim.Adam(trained, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.optim.step_size, gamma=cfg.optim.gamma)
    state = _State()
    if resume:
        state = _load_checkpoint(out / CHECKPOINT, model, optimizer, scheduler, ctx)
    elif ctx.rank > 0:
        torch.manual_seed(cfg.train.seed + ctx.rank)  # own dropout stream per rank; init was rank 0's
    net: nn.Module = model
    if ctx.distributed:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            net = nn.parallel.DistributedDataParallel(
                net,
                device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=True,  # heads without targets in a cache get no gradient
            )

    sampler = GlobalBatchSampler(len(train_ds), cfg.train.batch_size, ctx.world_size, ctx.rank, cfg.train.seed)
    val_sampler = ShardSampler(len(val_ds), cfg.train.val_batch_size, ctx.world_size, ctx.rank)
    pin = device.type == "cuda"
    loader = make_loader(train_ds, sampler, cfg.train.workers, cfg.train.seed, pin)
    val_loader = make_loader(val_ds, val_sampler, cfg.train.workers, cfg.train.seed, pin)
    max_steps = cfg.train.max_steps or math.inf
    max_epochs = cfg.train.epochs or math.inf
    result = TrainResult(out, state.step, state.epoch, history=state.history)
    if state.step >= max_steps or state.epoch >= max_epochs:
        result.finished = True
        say(
            f"pmapnet: run {out} is already done ({state.step} steps, {state.epoch} epochs); raise --epochs or --max-steps"
        )
        return result

    created = False
    if ctx.is_main and not resume:
        out.mkdir(parents=True, exist_ok=True)
        created = True
    ddp.barrier(ctx)
    wrote_checkpoint = resume
    try:
        if ctx.is_main:
            write_bytes_atomic(out / CONFIG, _config_text(cfg, kind).encode())
            if not resume:
                write_json_atomic(out / RUN_INFO, _run_info(cfg, kind, inputs, ctx))
        amp = cfg.train.amp and device.type == "cuda"
        total_rate_samples, total_rate_seconds = 0, 0.0
        while state.step < max_steps and state.epoch < max_epochs:
            sampler.set_epoch(state.epoch, skip=state.batch_in_epoch)
            model.set_epoch(state.epoch)
            net.train()
            lr = optimizer.param_groups[0]["lr"]
            bar = _bar(show_bar, len(sampler), state)
            tick = time.perf_counter()
            stopped_early = False
            for batch in loader:
                batch = {k: v.to(device, non_blocking=pin) for k, v in batch.items()}
                with torch.autocast("cuda", dtype=torch.bfloat16) if amp else nullcontext():
                    outputs = net(batch)
                outputs = {k: v.float() if v.is_floating_point() else v for k, v in outputs.items()}
                loss, _parts = loss_fn(outputs, batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.optim.grad_clip > 0:
                    nn.utils.clip_grad_norm_(trained, cfg.optim.grad_clip)
                optimizer.step()
                value = ddp.mean_over_ranks(ctx, float(loss.detach()))
                state.step += 1
                state.batch_in_epoch += 1
                state.epoch_steps += 1
                state.epoch_loss_sum += value
                result.losses.append(value)
                now = time.perf_counter()
                state.epoch_seconds += now - tick
                tick = now
                rate = state.epoch_steps * cfg.train.batch_size / max(state.epoch_seconds, 1e-9)
                if bar is not None:
                    bar.set_postfix(loss=f"{value:.4f}", samples_per_s=f"{rate:.1f}", refresh=False)
                    bar.update()
                if cfg.train.checkpoint_every and state.step % cfg.train.checkpoint_every == 0:
                    _save_checkpoint(out, model, optimizer, scheduler, state, cfg, ctx, kind)
                    wrote_checkpoint = True
                if state.step >= max_steps:
                    stopped_early = state.batch_in_epoch < sampler.batches_per_epoch
                    break
            if bar is not None:
                bar.close()
            total_rate_samples += state.epoch_steps * cfg.train.batch_size
            total_rate_seconds += state.epoch_seconds
            metrics = validate(net, val_loader, val_ds.grid, ctx, device, amp, kind=kind)
            row = _row(state, metrics, lr, not stopped_early, cfg.train.batch_size)
            state.history.append(row)
            say(_summary(row))
            if not stopped_early:
                scheduler.step()
                state.epoch += 1
                state.batch_in_epoch = 0
                state.epoch_loss_sum, state.epoch_steps, state.epoch_seconds = 0.0, 0, 0.0
            _save_checkpoint(out, model, optimizer, scheduler, state, cfg, ctx, kind)
            wrote_checkpoint = True
            if ctx.is_main:
                _write_metrics(out / METRICS, state.history)
    except BaseException:
        if created and not wrote_checkpoint:
            shutil.rmtree(out, ignore_errors=True)
        raise
    result.step, result.epoch, result.history = state.step, state.epoch, state.history
    result.samples_per_s = total_rate_samples / total_rate_seconds if total_rate_seconds > 0 else float("nan")
    result.finished = True
    return result


def _silent(line: str) -> None:
    pass


def _bar(show: bool, total: int, state: _State) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=f"epoch {state.epoch + 1}", unit=" steps", file=sys.stderr, leave=False)


def _config_text(cfg: RunConfig, kind: str) -> str:
    """``config.toml`` of a run: the tables its kind uses (pre-training: [mae] always; refine: [mae], the
    MAE run's architecture, and [refine], so the run reloads without the MAE run)."""
    sections = cfg.used_sections()
    extra = {"sd": (), "mae-pretrain": ("mae",), "refine": ("mae", "refine")}[kind]
    sections = (*sections, *(s for s in extra if s not in sections))
    return to_toml(cfg, f"pmapnet run configuration (resolved; a {kind!r} run)", sections)


def _run_info(cfg: RunConfig, kind: str, inputs: dict[str, Any], ctx: ddp.DistContext) -> dict[str, Any]:
    import sdprior

    return {
        "format": "pmapnet-run",
        "kind": kind,
        "inputs": inputs,
        "world_size": ctx.world_size,
        "per_rank_batch_size": cfg.train.batch_size // ctx.world_size,
        "versions": {"pmapnet": __version__, "sdprior": sdprior.__version__, "torch": torch.__version__},
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


# -- validation -----------------------------------------------------------------------------------------


def predictions(seg_logits: torch.Tensor) -> np.ndarray:
    """The saved prediction form of (B, 4, H, W) segmentation logits: soft-max probabilities over
    (background, divider, ped_crossing, boundary) as float16 numpy (``pmapnet predict``'s ``pred.npy``);
    sdprior's metrics take the arg-max of the 4 channels (background first)."""
    return torch.softmax(seg_logits.float(), dim=1).to(torch.float16).cpu().numpy()


class MaskedAreaIoU:
    """IoU of a reconstruction over the masked area (MAE pre-training): for class ``c``, intersection and
    union of the arg-max prediction (background first, sdprior's rule) and the GT, counted over the pixels
    whose ``c`` channel the mask zeroed (``masked[:, 1 + c]``), pooled over the set like sdprior's IoU.
    ``fraction``: the masked share of each class channel's pixels. Picklable; :meth:`merge` adds another
    rank's counts."""

    def __init__(self) -> None:
        n = len(CLASSES)
        self.inter = np.zeros(n, np.int64)
        self.union = np.zeros(n, np.int64)
        self.masked = np.zeros(n, np.int64)
        self.total = 0

    def update(self, seg_logits: torch.Tensor, gt: torch.Tensor, masked: torch.Tensor) -> None:
        """``seg_logits`` (B, 4, H, W), ``gt`` (B, 3, H, W) 0/1, ``masked`` (B, 4, H, W) bool."""
        label = seg_logits.argmax(dim=1, keepdim=True)  # (B, 1, H, W), 0 = background
        classes = torch.arange(1, len(CLASSES) + 1, device=label.device).view(1, -1, 1, 1)
        pred, truth, area = label == classes, gt > 0.5, masked[:, 1:].bool()
        self.inter += ((pred & truth) & area).sum(dim=(0, 2, 3)).cpu().numpy()
        self.union += ((pred | truth) & area).sum(dim=(0, 2, 3)).cpu().numpy()
        self.masked += area.sum(dim=(0, 2, 3)).cpu().numpy()
        self.total += int(label.numel())

    def merge(self, other: MaskedAreaIoU) -> None:
        self.inter += other.inter
        self.union += other.union
        self.masked += other.masked
        self.total += other.total

    def result(self) -> dict[str, Any]:
        """``{"iou": {class: IoU or None}, "miou": mean of the defined ones or None, "fraction": {class: share}}``."""
        iou = {c: (float(self.inter[i] / self.union[i]) if self.union[i] else None) for i, c in enumerate(CLASSES)}
        defined = [v for v in iou.values() if v is not None]
        fraction = {c: (float(self.masked[i] / self.total) if self.total else None) for i, c in enumerate(CLASSES)}
        return {"iou": iou, "miou": sum(defined) / len(defined) if defined else None, "fraction": fraction}


def _merged(ctx: ddp.DistContext, accumulator: Any) -> Any:
    gathered = ddp.all_gather_objects(ctx, accumulator)
    merged = gathered[0]
    for other in gathered[1:]:
        merged.merge(other)
    return merged


@torch.no_grad()
def validate(
    net: nn.Module,
    loader: DataLoader,
    grid: Any,
    ctx: ddp.DistContext,
    device: torch.device,
    amp: bool = False,
    ap: bool = False,
    kind: str = "sd",
) -> dict[str, Any]:
    """Metrics of ``net`` on ``loader`` (this rank's shard), merged over the ranks with
    :meth:`sdprior.metrics.Evaluator.merge`: the ``sdprior eval-rasters`` JSON object (IoU only unless ``ap``)
    of the ``"seg"`` output. ``kind`` ``refine`` adds ``"S"``: the same object for the SD model's own
    ``"sd_seg"`` (one forward gives both); ``mae-pretrain`` adds ``"masked_area"``
    (:meth:`MaskedAreaIoU.result`) and ``"input"`` (the masked input scored as a prediction: IoU only)."""
    from sdprior.metrics import Evaluator

    was_training = net.training
    model: Any = getattr(net, "module", net)
    model.set_epoch(EVAL_EPOCH)  # the training loop sets the next epoch again
    net.eval()
    evaluator = Evaluator(grid, ap=ap)
    extra: dict[str, Any] = {}
    if kind == "refine":
        extra["S"] = Evaluator(grid, ap=ap)
    elif kind == "mae-pretrain":
        extra = {"masked_area": MaskedAreaIoU(), "input": Evaluator(grid, ap=False)}
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        with torch.autocast("cuda", dtype=torch.bfloat16) if amp else nullcontext():
            outputs = net(batch)
        gt = batch["gt"].to(torch.uint8).cpu().numpy()
        evaluator.update(predictions(outputs["seg"]), gt)
        if kind == "refine":
            extra["S"].update(predictions(outputs["sd_seg"]), gt)
        elif kind == "mae-pretrain":
            extra["masked_area"].update(outputs["seg"].float(), batch["gt"], outputs["masked"])
            extra["input"].update(outputs["input"].float().cpu().numpy(), gt)  # arg-max, background first
    result = _merged(ctx, evaluator).result()
    for key, accumulator in extra.items():
        result[key] = _merged(ctx, accumulator).result()
    net.train(was_training)
    return result


def _row(state: _State, metrics: dict[str, Any], lr: float, complete: bool, batch_size: int) -> dict[str, Any]:
    row: dict[str, Any] = {
        "epoch": state.epoch + 1,
        "step": state.step,
        "complete": int(complete),
        "train_loss": state.epoch_loss_sum / state.epoch_steps if state.epoch_steps else float("nan"),
        "val_miou": _num(metrics.get("miou")),
    }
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


def _num(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _summary(row: dict[str, Any]) -> str:
    bands = "  ".join(
        f"{k[len('val_miou_') :]} m {100 * v:.1f}" for k, v in row.items() if k[len("val_miou_") :][:1].isdigit()
    )
    extra = ""
    if "val_miou_S" in row:
        extra = f", S {100 * row['val_miou_S']:.2f}%"
    if "val_masked_miou" in row:
        extra = f", masked area {100 * row['val_masked_miou']:.2f}% (masked input {100 * row['val_input_miou']:.2f}%)"
    return (
        f"epoch {row['epoch']}{'' if row['complete'] else ' (partial)'}: step {row['step']}, "
        f"loss {row['train_loss']:.4f}, val mIoU {100 * row['val_miou']:.2f}% ({bands}){extra}, "
        f"lr {row['lr']:.2g}, {row['seconds']:.1f} s"
    )


def _write_metrics(path: Path, history: list[dict[str, Any]]) -> None:
    """``metrics.csv`` from the history rows (atomic; union of columns in first-seen order)."""
    columns: list[str] = []
    for row in history:
        columns += [k for k in row if k not in columns]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: _csv_value(row.get(k)) for k in columns})
    write_bytes_atomic(path, buffer.getvalue().encode())


def _csv_value(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return "" if value is None else value


def read_metrics(run_dir: str | Path) -> list[dict[str, str]]:
    """The rows of a run's ``metrics.csv`` (strings)."""
    with open(Path(run_dir) / METRICS, newline="") as fh:
        return list(csv.DictReader(fh))


# -- checkpoints ----------------------------------------------------------------------------------------


def _rng_state() -> dict[str, Any]:
    np_state: Any = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _save_checkpoint(
    out: Path,
    model: Any,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    state: _State,
    cfg: RunConfig,
    ctx: ddp.DistContext,
    kind: str = "sd",
) -> None:
    """Write ``checkpoint.pt`` atomically (rank 0; every rank's RNG state is gathered into it)."""
    rng = ddp.all_gather_objects(ctx, _rng_state())
    if not ctx.is_main:
        return
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "config": cfg.to_dict(),
        "grid": model.grid.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": rng,
        "world_size": ctx.world_size,
        "epoch": state.epoch,
        "batch_in_epoch": state.batch_in_epoch,
        "step": state.step,
        "epoch_loss_sum": state.epoch_loss_sum,
        "epoch_steps": state.epoch_steps,
        "epoch_seconds": state.epoch_seconds,
        "history": state.history,
    }
    with atomic_path(out / CHECKPOINT, suffix=".pt") as tmp:
        torch.save(payload, tmp)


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
    return payload


def _load_checkpoint(
    path: Path, model: nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, ctx: ddp.DistContext
) -> _State:
    payload = read_checkpoint(path)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise RunError(f"{path} does not fit this model ({str(exc).splitlines()[0][:200]})") from None
    optimizer.load_state_dict(payload["optimizer"])
    scheduler.load_state_dict(payload["scheduler"])
    rng = payload["rng"]
    if payload.get("world_size", 1) != ctx.world_size:
        warnings.warn(
            f"resuming a {payload.get('world_size')}-process run on {ctx.world_size} processes: the RNG streams "
            "differ from the uninterrupted run",
            stacklevel=2,
        )
    if ctx.rank < len(rng):
        _set_rng_state(rng[ctx.rank])
    return _State(
        epoch=int(payload["epoch"]),
        batch_in_epoch=int(payload["batch_in_epoch"]),
        step=int(payload["step"]),
        epoch_loss_sum=float(payload["epoch_loss_sum"]),
        epoch_steps=int(payload["epoch_steps"]),
        epoch_seconds=float(payload["epoch_seconds"]),
        history=list(payload["history"]),
    )


def default_run_dir(cfg: RunConfig, kind: str = "sd") -> Path:
    """``runs/<fusion>-<bev source>-<YYYYmmdd-HHMMSS>`` (used when no ``--out`` is given); a refine run
    ``runs/refine-<fusion>-<bev source>-<stamp>``, an MAE pre-training run ``runs/mae-<mask mode>-<stamp>``."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    if kind == "mae-pretrain":
        return Path("runs") / f"mae-{cfg.mae.mask.mode}-{stamp}"
    prefix = "refine-" if kind == "refine" else ""
    return Path("runs") / f"{prefix}{cfg.model.fusion}-{cfg.model.bev_source}-{stamp}"


def checkpoint_exists(run_dir: str | Path) -> bool:
    return os.path.isfile(Path(run_dir) / CHECKPOINT)
