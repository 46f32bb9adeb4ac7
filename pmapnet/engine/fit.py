"""Training: :func:`fit` trains (or resumes) a run of any kind in one process, or as one rank of a
``torchrun`` job. ``pmapnet train`` and ``pmapnet pretrain-mae`` run it; so can a notebook.

What a run is (P-MapNet's recipe, train.py of jike5/P-MapNet, unless stated): Adam (lr 5e-4, weight
decay 1e-7), StepLR stepped once per epoch (the reference hard-codes step 3, gamma 0.1; here
``optim.step_size`` / ``optim.gamma``), gradient-norm clipping at 5, the losses of
:mod:`pmapnet.losses`; float32 on CPU, bfloat16 autocast on CUDA (``train.amp``). The kind of run
(:mod:`pmapnet.runs.kinds`) decides the model, what it reads and what validation scores.

Seeding: sample order as :mod:`pmapnet.data.sampling` documents; batch norm is synchronised across
processes (:mod:`pmapnet.engine.distributed`), so a W-process run computes what one process computes up
to float rounding. Model initialisation, dropout and Python/numpy RNGs are seeded from ``train.seed``;
per-sample randomness (online SD noise, the observed-BEV simulation, SD dropout, MAE masks) is seeded
by (seed, epoch, sample index) and so independent of batching, workers and processes. Dropout draws are
per process: with dropout > 0 a W-process run is a different (equally valid) random draw than a
one-process run.

Checkpoints (:mod:`pmapnet.runs.checkpoint`) are written at every ``metrics.csv`` row (each epoch's end
and each validation: ``train.val_every_epochs`` / ``train.val_every_steps``), every
``train.checkpoint_every`` steps, every ``train.checkpoint_minutes``, on SIGINT/SIGTERM and when the budget
ends, so a resume continues exactly where the run stopped; a signal at a step that owes a row checkpoints
at once and the resumed run writes the row first. What a run keeps besides (``best.pt``, the last K and
per-epoch checkpoints) and early stopping are :mod:`.retention`'s, the learning-rate warm-up
:mod:`.schedule`'s, the TensorBoard events :mod:`.tensorboard`'s. The run directory is
:mod:`pmapnet.runs.layout`'s; ``metrics.csv`` is :mod:`.history`'s.
"""

from __future__ import annotations

import contextlib
import math
import random
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import default_collate

from sdprior.cache import CacheDataset

from .. import registry
from ..config import RunConfig
from ..data import (
    GlobalBatchSampler,
    MapDataset,
    SDInput,
    ShardSampler,
    check_compatible,
    check_same_grid,
    default_bev_dir,
    make_loader,
    open_cache,
)
from ..data.checks import check_sd_coverage, verify_caches
from ..data.tokens import reads_tokens
from ..devices import autocast, resolve_device
from ..errors import ConfigError, DataError, DivergedError, Interrupted, RunError
from ..models.bev import BEVSource, bev_source_class, init_pretrained
from ..models.sd_tokens import token_vocab_sizes
from ..report import epoch_summary
from ..runs.checkpoint import (
    TrainState,
    checkpoint_payload,
    resume_from,
    rng_state,
    set_rng_state,
    software_versions,
    write_checkpoint,
)
from ..runs.kinds import RunKind, get_kind, kind_of
from ..runs.layout import (
    CHECKPOINT,
    check_new_run_dir,
    check_resumable,
    read_run_info,
    resolve_config,
    write_run_config,
    write_run_info,
)
from ..runs.lock import RunLock
from . import distributed as ddp
from .history import StepLog, metrics_row, write_metrics
from .retention import Keeper, Watch, check_best_metric
from .schedule import warmed_up, warmup_factor
from .signals import StopRequests
from .tensorboard import TensorBoardLog
from .validate import validate


@dataclass
class TrainResult:
    """What :func:`fit` did: the run directory, steps done, the loss of each step this call ran
    (global-batch mean, in order), the metrics history (all rows of ``metrics.csv``), the best row and
    whether early stopping ended the run."""

    run_dir: Path
    step: int
    epoch: int
    losses: list[float] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    samples_per_s: float = float("nan")
    finished: bool = False
    kind: str = "sd"
    #: the best row by ``train.best_metric`` (``metric``, ``value``, ``step``, ``epoch``; None: none yet or unset)
    best: dict[str, Any] | None = None
    #: why early stopping ended the run ("" when it did not)
    stopped: str = ""


def fit(
    train_cache: str | Path,
    val_cache: str | Path,
    out: str | Path,
    *,
    config: RunConfig | str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    kind: str | None = None,
    resume: bool = False,
    bev_source: BEVSource | None = None,
    train_bev_dir: str | Path | None = None,
    val_bev_dir: str | Path | None = None,
    quiet: bool = False,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train (or ``resume``) the run in ``out`` on ``train_cache``, validating on ``val_cache`` every epoch.

    ``config``: a :class:`~pmapnet.config.RunConfig` or a TOML path (``None``: defaults); ``overrides``:
    dotted keys over it (``{"model.fusion": "none"}``). With ``resume`` the run continues with its own
    ``config.toml``; ``config`` and ``overrides`` may repeat it and extend the budget
    (:func:`pmapnet.runs.layout.resolve_config`). ``kind``: ``"mae-pretrain"`` pre-trains the HD prior's
    masked autoencoder on the caches' ground truth alone; ``None`` (or ``"sd"`` / ``"refine"``): the
    SD-prior model, refined by an MAE when ``refine.mae_run`` is set (S+H). ``bev_source``: a
    :class:`pmapnet.BEVSource` instance to train as the model's BEV source (its class is recorded as
    ``model.bev_source``, ``module:Class``, so ``pmapnet eval``/``predict`` can build it again: define it
    in an importable module). ``train_bev_dir`` / ``val_bev_dir``: cached BEV features for a source
    that requires them (default ``<cache>/bev``). ``progress``: a tqdm bar on stderr (``None``: when
    stderr is a terminal and not ``quiet``); ``log`` gets the one-line epoch summaries (default stderr,
    silent when ``quiet``). Every input is checked before anything is written; a run that fails before
    its first checkpoint leaves no run directory behind.
    """
    out = Path(out)
    overrides = dict(overrides or {})
    if bev_source is not None:
        if not isinstance(bev_source, BEVSource):
            raise TypeError(f"bev_source must be a pmapnet.BEVSource; got {type(bev_source).__name__}")
        overrides["model.bev_source"] = _source_name(type(bev_source))
        overrides["model.bev_channels"] = bev_source.channels
    if resume and not out.is_dir():
        check_resumable(out)  # nothing to resume: refused before the lock would create the directory
    created = not out.exists()
    lock = RunLock.acquire(out) if ddp.env_rank() == 0 else None  # one training per run directory
    try:
        # under the lock: a second training into this directory is refused as in use, whatever the first did
        if resume:
            check_resumable(out)
        else:
            check_new_run_dir(out)
        return _fit(train_cache, val_cache, out, config, overrides, kind, resume, bev_source, (train_bev_dir, val_bev_dir),
                    quiet, progress, log)  # fmt: skip
    except BaseException:
        if created and lock is not None and not (out / CHECKPOINT).exists():
            shutil.rmtree(out, ignore_errors=True)  # a run that failed before its first checkpoint leaves nothing
        raise
    finally:
        if lock is not None:
            lock.release()


def _fit(
    train_cache: str | Path,
    val_cache: str | Path,
    out: Path,
    config: RunConfig | str | Path | None,
    overrides: dict[str, Any],
    kind: str | None,
    resume: bool,
    bev_source: BEVSource | None,
    bev_dirs: tuple[str | Path | None, str | Path | None],
    quiet: bool,
    progress: bool | None,
    log: Callable[[str], None] | None,
) -> TrainResult:
    if resume:
        saved = get_kind(str(read_run_info(out).get("kind", "sd")), str(out))
        cfg = resolve_config(config, overrides, out, tables=saved.tables)
    else:
        cfg = resolve_config(config, overrides)
    run_kind = kind_of(cfg, kind)
    if resume and saved is not run_kind:
        raise RunError(f"run {out} is a {saved.name!r} run; continue it with '{saved.command} ... --resume'")
    # the batch / world-size rule before any process group starts
    world = ddp.env_world_size()
    if cfg.train.batch_size % world:
        raise ConfigError(
            f"train.batch_size {cfg.train.batch_size} is the global batch; it must be a multiple of the {world} "
            "processes",
            key="train.batch_size",
        )

    train_data = _open(train_cache, "training", run_kind)
    val_data = _open(val_cache, "validation", run_kind)
    if cfg.data.verify:
        verify_caches((train_data, "training"), (val_data, "validation"))
    (check_compatible if run_kind.reads_sd else check_same_grid)(train_data, val_data)
    grid = train_data.grid
    _check_config_grid(cfg, grid)
    if run_kind.reads_sd:
        sd_channels = int(train_data.array_info("sd").shape[0])
        if cfg.model.sd_channels != sd_channels:
            if resume:
                raise DataError(f"run {out} has {cfg.model.sd_channels} SD channels; these caches have {sd_channels}")
            cfg = cfg.override({"model.sd_channels": sd_channels}, "caches")
    if not resume:
        cfg = run_kind.prepare(cfg, grid)
        if run_kind.reads_sd and reads_tokens(cfg.model) and not cfg.model.token_vocab:  # recorded in the run
            cfg = cfg.override({"model.token_vocab": list(token_vocab_sizes())}, "sdprior")

    train_ds, val_ds = _datasets(cfg, run_kind, train_data, val_data, *bev_dirs)
    inputs = {"train_cache": train_ds.describe(), "val_cache": val_ds.describe()}
    if run_kind.reads_sd and registry.is_plugin(cfg.model.bev_source):
        cls = type(bev_source) if bev_source is not None else bev_source_class(cfg.model.bev_source)
        inputs["bev_source"] = {"class": cfg.model.bev_source, "file": registry.source_file(cls)}
    elif run_kind.reads_sd and registry.plugin_parts(cfg.model.bev_source):  # a combination with plug-ins
        files = [registry.source_file(bev_source_class(p)) for p in registry.plugin_parts(cfg.model.bev_source)]
        inputs["bev_source"] = {"class": cfg.model.bev_source, "file": files[0], "files": files}
    if resume:
        _check_same_inputs(out, inputs)
    if run_kind.reads_sd and cfg.model.uses_sd and cfg.data.online_noise:
        noise = f"the online SD noise (data.sd_noise_xy_m = {cfg.data.sd_noise_xy_m:g}, data.sd_noise_yaw_deg = {cfg.data.sd_noise_yaw_deg:g})"
        check_sd_coverage(train_ds, "training", noise)

    ctx = ddp.init(resolve_device(cfg.train.device).type)
    try:
        return _run(cfg, run_kind, train_ds, val_ds, out, resume, inputs, ctx, bev_source, quiet, progress, log)
    finally:
        ddp.shutdown(ctx)


def _source_name(cls: type) -> str:
    """The ``model.bev_source`` value of a source class: its built-in name, else ``module:Class``."""
    ref = registry.reference(cls)
    return next((name for name, target in registry.BEV_SOURCES.items() if target == ref), ref)


def _open(path: str | Path, role: str, kind: RunKind) -> CacheDataset:
    """A cache for ``role``; for a kind that reads no SD input without its SD rasters (a cache may lack them)."""
    cache = open_cache(path, role, why="" if kind.reads_sd else "MAE pre-training learns from it")
    if not kind.reads_sd:
        cache = CacheDataset(cache.path, arrays=[a for a in cache.available if a != "sd"], copy=False)
    return cache


def _check_config_grid(cfg: RunConfig, grid: Any) -> None:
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


def _datasets(
    cfg: RunConfig,
    kind: RunKind,
    train_data: CacheDataset,
    val_data: CacheDataset,
    train_bev_dir: str | Path | None,
    val_bev_dir: str | Path | None,
) -> tuple[MapDataset, MapDataset]:
    """The training and validation datasets of a run: the SD input the kind reads (with the online
    noise of ``[data]`` in training), and the cached BEV features its BEV source requires."""
    requires = bev_source_class(cfg.model.bev_source).requires if kind.reads_sd else ()
    wants_bev = "bev" in requires
    points = "points" in requires
    cameras = cfg.model.camera.cameras if "images" in requires else None
    for name, given in (("train_bev_dir", train_bev_dir), ("val_bev_dir", val_bev_dir)):
        if given is not None and not wants_bev:
            source = cfg.model.bev_source if kind.reads_sd else f"of a {kind.name} run (none)"
            raise ConfigError(
                f"{name} is given but the BEV source {source} reads no cached BEV features (they would be "
                "ignored); train with model.bev_source 'cached' (or a source that requires 'bev') to use them",
                key=name,
            )
    if not kind.reads_sd:
        return MapDataset(train_data, sd=None), MapDataset(val_data, sd=None, role="validation")
    noise = cfg.data
    sd_train = (
        SDInput("noise", noise.sd_noise_xy_m, noise.sd_noise_yaw_deg, cfg.train.seed)
        if noise.online_noise
        else SDInput()
    )
    train_ds = MapDataset(
        train_data,
        sd_train,
        bev_dir=(train_bev_dir or default_bev_dir(train_data)) if wants_bev else None,
        bev_channels=cfg.model.bev_channels,
        points=points,
        max_points=cfg.data.max_points,
        points_seed=cfg.train.seed,
        cameras=cameras,
        image_size=cfg.model.camera.image_size,
        tokens=reads_tokens(cfg.model),
        token_vocab=cfg.model.token_vocab,
    )
    val_ds = MapDataset(
        val_data,
        bev_dir=(val_bev_dir or default_bev_dir(val_data)) if wants_bev else None,
        bev_channels=cfg.model.bev_channels,
        role="validation",
        points=points,
        max_points=cfg.data.max_points,
        points_seed=cfg.train.seed,
        cameras=cameras,
        image_size=cfg.model.camera.image_size,
        tokens=reads_tokens(cfg.model),
        token_vocab=cfg.model.token_vocab,
    )
    return train_ds, val_ds


def _check_same_inputs(out: Path, inputs: dict[str, Any]) -> None:
    """A resumed run reads the caches it started with (metrics.csv must not mix two validation sets)."""
    recorded = read_run_info(out).get("inputs", {})
    for key, role in (("train_cache", "training"), ("val_cache", "validation")):
        before, now = recorded.get(key, {}), inputs[key]
        if before.get("samples_sha256") and before.get("samples_sha256") != now.get("samples_sha256"):
            raise DataError(
                f"run {out} was {'trained' if key == 'train_cache' else 'validated'} on {before.get('path')}; this "
                f"{role} cache ({now.get('path')}) holds other samples; resume with the same {role} cache"
            )


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _silent(line: str) -> None:
    pass


def _bar(show: bool, total: int, state: TrainState) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=f"epoch {state.epoch + 1}", unit=" steps", file=sys.stderr, leave=False)


def _interrupted(signal_name: str, step: int, out: Path) -> Interrupted:
    return Interrupted(
        f"stopped by {signal_name} at step {step}; checkpoint saved in {out} (the same command plus --resume "
        "continues it)",
        signal_name,
    )


def _run(
    cfg: RunConfig,
    kind: RunKind,
    train_ds: MapDataset,
    val_ds: MapDataset,
    out: Path,
    resume: bool,
    inputs: dict[str, Any],
    ctx: ddp.DistContext,
    bev_source: BEVSource | None,
    quiet: bool,
    progress: bool | None,
    log: Callable[[str], None] | None,
) -> TrainResult:
    from ..losses import PMapNetLoss

    device = resolve_device(cfg.train.device, ctx.local_rank)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    say = log if log is not None else (lambda line: print(line, file=sys.stderr, flush=True))
    if quiet or not ctx.is_main:
        say = _silent
    show_bar = (progress if progress is not None else (not quiet and sys.stderr.isatty())) and ctx.is_main
    check_best_metric(cfg.train.best_metric, kind.name, train_ds.grid)

    _seed_everything(cfg.train.seed)
    model: Any = kind.build(cfg, train_ds.grid, bev_source)
    if not resume:
        init_pretrained(model)  # the BEV sources' own weights files (model.camera.weights)
        kind.init_weights(model, cfg)  # refine: the pre-trained MAE (and the SD run of init_sd)
    model = ddp.sync_batchnorm(model.to(device), ctx)
    loss_fn = PMapNetLoss(cfg.loss).to(device)
    trained = [p for p in model.parameters() if p.requires_grad]  # refine.freeze_sd: the MAE head only
    optimizer = torch.optim.Adam(trained, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.optim.step_size, gamma=cfg.optim.gamma)
    state = TrainState()
    if resume:
        state = resume_from(out / CHECKPOINT, model, optimizer, scheduler, ctx.rank, ctx.world_size)
    elif ctx.rank > 0:
        torch.manual_seed(cfg.train.seed + ctx.rank)  # own dropout stream per rank; init was rank 0's
    amp = cfg.train.amp and device.type == "cuda"
    net: nn.Module = model
    if ctx.distributed:
        model.set_epoch(state.epoch)
        unused = _unused_parameters(model, loss_fn, train_ds, cfg.train.batch_size // ctx.world_size, device, amp)
        # the parameters the loss never reaches (a head without targets in the caches or with loss weight 0)
        # get no gradient; DDP would wait for them, and with find_unused_parameters it searches for them from
        # the model's outputs (where those heads are used) on every step and prints a per-rank notice that
        # it found none. Told of them once, DDP neither reduces nor waits for them: the same gradients,
        # no search, no notice. (A documented static method, named with an underscore in torch.)
        ddp_cls = nn.parallel.DistributedDataParallel
        ddp_cls._set_params_and_buffers_to_ignore_for_model(model, unused)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            net = ddp_cls(net, device_ids=[device.index] if device.type == "cuda" else None)

    sampler = GlobalBatchSampler(len(train_ds), cfg.train.batch_size, ctx.world_size, ctx.rank, cfg.train.seed)
    val_sampler = ShardSampler(len(val_ds), cfg.train.val_batch_size, ctx.world_size, ctx.rank)
    pin = device.type == "cuda"
    loader = make_loader(train_ds, sampler, cfg.train.workers, cfg.train.seed, pin)
    val_loader = make_loader(val_ds, val_sampler, cfg.train.workers, cfg.train.seed, pin)
    max_steps = cfg.train.max_steps or math.inf
    max_epochs = cfg.train.epochs or math.inf
    result = TrainResult(out, state.step, state.epoch, history=state.history, kind=kind.name)
    watch = Watch.replay(cfg.train, state.history)
    result.best = watch.summary() if watch is not None else None
    keeper = Keeper(out, cfg.train) if ctx.is_main else None
    if keeper is not None and resume:  # also for a finished run: the links its last row may lack
        keeper.recover(state.history[-1] if state.history else None, state.step, watch)
    if watch is not None and watch.stop:
        result.finished, result.stopped = True, watch.reason()
        say(
            f"pmapnet: run {out} is finished: early stopping ended it at step {state.step}: {watch.reason()}; raise "
            "train.early_stop_patience to continue it"
        )
        return result
    pending = _pending_row(cfg, state, sampler.batches_per_epoch, max_steps) if resume else None
    if pending is None and (state.step >= max_steps or state.epoch >= max_epochs):
        result.finished = True
        say(
            f"pmapnet: run {out} is already done ({state.step} steps, {state.epoch} epochs); raise train.epochs or "
            "train.max_steps"
        )
        return result

    # the step of the last checkpoint written or read (None: none yet) and when it was written
    last_checkpoint: dict[str, Any] = {"step": state.step if resume else None, "time": time.monotonic()}

    def checkpoint() -> None:
        bad = next((name for name, p in model.named_parameters() if not bool(torch.isfinite(p).all())), None)
        if bad is not None:  # never replace a good checkpoint with non-finite weights
            raise DivergedError(f"training diverged by step {state.step}: parameter {bad} is not finite; {_kept()}")
        rng = ddp.all_gather_objects(ctx, rng_state())
        if ctx.is_main:
            payload = checkpoint_payload(model, kind.name, cfg, state, optimizer, scheduler, rng, ctx.world_size)
            write_checkpoint(out / CHECKPOINT, payload)
        last_checkpoint.update(step=state.step, time=time.monotonic())

    def _kept() -> str:
        step = last_checkpoint["step"]
        return "no checkpoint was written" if step is None else f"the last checkpoint (step {step}) is kept"

    if ctx.is_main:
        if not resume:
            out.mkdir(parents=True, exist_ok=True)
        write_run_config(out, cfg, kind.name, kind.sections)
        if not resume:
            write_run_info(out, kind.name, inputs, ctx.world_size, cfg.train.batch_size, software_versions())
    ddp.barrier(ctx)
    board = TensorBoardLog(out, cfg.train.tensorboard and ctx.is_main, state.step if resume else None)
    steps_log = StepLog(out, cfg.train.log_every if ctx.is_main else 0, state.step if resume else None, board)
    every_s = cfg.train.checkpoint_minutes * 60.0
    val_steps, val_epochs = cfg.train.val_every_steps, cfg.train.val_every_epochs
    warmup = cfg.optim.warmup_steps, cfg.optim.warmup_start_factor
    total_rate_samples, total_rate_seconds = 0, 0.0

    def row_point(complete: bool, validated: bool) -> bool:
        """A metrics.csv row at this step (validated or not): the row, its checkpoint and what the run keeps;
        True when early stopping ends the run here."""
        metrics = validate(net, val_loader, kind, val_ds.grid, ctx, device, amp) if validated else None
        model.set_epoch(state.epoch)  # validation draws at the evaluation epoch; training goes on in this one
        row = metrics_row(state, metrics, optimizer.param_groups[0]["lr"], complete, cfg.train.batch_size)
        state.history.append(row)
        say(epoch_summary(row))
        best = watch.observe(row) if watch is not None else False
        if complete:
            scheduler.step()
            state.start_epoch()
        checkpoint()
        if ctx.is_main:
            write_metrics(out, state.history)
            board.metrics_row(row)
            if keeper is not None:
                keeper.keep(row, best)
        result.best = watch.summary() if watch is not None else None
        return watch is not None and watch.stop

    stopping = False
    with StopRequests() as stop, contextlib.closing(steps_log), contextlib.closing(board):
        if pending is not None:  # the row a signal pre-empted: the uninterrupted run wrote it at this step
            stopping = row_point(*pending)
        while not stopping and state.step < max_steps and state.epoch < max_epochs:
            sampler.set_epoch(state.epoch, skip=state.batch_in_epoch)
            model.set_epoch(state.epoch)
            net.train()
            lr = optimizer.param_groups[0]["lr"]
            bar = _bar(show_bar, len(sampler), state)
            tick = time.perf_counter()
            stopped_early = False
            for batch in loader:
                batch = {k: v.to(device, non_blocking=pin) for k, v in batch.items()}
                with autocast(device, amp):
                    outputs = net(batch)
                outputs = {k: v.float() if v.is_floating_point() else v for k, v in outputs.items()}
                loss, terms = loss_fn(outputs, batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                # the gradient norm before clipping (max_norm inf multiplies by 1: the same gradients)
                norm = nn.utils.clip_grad_norm_(trained, cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else math.inf)
                due = every_s > 0 and time.monotonic() - last_checkpoint["time"] >= every_s
                # one gather a step: every rank's loss and signal, rank 0's clock (all ranks decide alike)
                shared = ddp.all_gather_objects(ctx, (float(loss.detach()), stop.signal_name, due))
                value = shared[0][0] if len(shared) == 1 else sum(v for v, _, _ in shared) / ctx.world_size
                grad_norm = float(norm)
                if not (math.isfinite(value) and math.isfinite(grad_norm)):
                    raise DivergedError(
                        f"training diverged at step {state.step + 1}: loss {value:g}, gradient norm {grad_norm:g} "
                        f"(not applied; {_kept()}); lower optim.lr or check the inputs"
                    )
                factor = warmup_factor(state.step + 1, *warmup)
                with warmed_up(optimizer, factor):
                    optimizer.step()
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
                parts = {k: v for k, v in terms.items() if k != "loss"}
                steps_log.log(state.step, state.epoch + 1, value, parts, grad_norm, lr * factor, rate)
                signalled = next((name for _, name, _ in shared if name), None)
                last_batch = state.step >= max_steps or state.batch_in_epoch >= sampler.batches_per_epoch
                validating = bool(val_steps) and state.step % val_steps == 0 and not last_batch
                if validating and not signalled:  # a validation within the epoch (its end is validated below)
                    stopping = row_point(False, True)
                elif (
                    signalled
                    or shared[0][2]
                    or (cfg.train.checkpoint_every and state.step % cfg.train.checkpoint_every == 0)
                ):
                    checkpoint()  # a signal at a step due for validation: the resumed run validates it first
                if signalled:
                    if bar is not None:
                        bar.close()
                    raise _interrupted(signalled, state.step, out)
                if stopping:
                    break
                if state.step >= max_steps:
                    stopped_early = state.batch_in_epoch < sampler.batches_per_epoch
                    break
            if bar is not None:
                bar.close()
            total_rate_samples += state.epoch_steps * cfg.train.batch_size
            total_rate_seconds += state.epoch_seconds
            if stopping:  # early stopping at a validation within the epoch: its row and checkpoint are written
                break
            complete = not stopped_early
            final = state.step >= max_steps or (complete and state.epoch + 1 >= max_epochs)
            validated = (
                (complete and val_epochs > 0 and (state.epoch + 1) % val_epochs == 0)
                or (val_steps > 0 and state.step % val_steps == 0)
                or (final and cfg.train.validates)
            )
            stopping = row_point(complete, validated)
            signalled = next((name for name in ddp.all_gather_objects(ctx, stop.signal_name) if name), None)
            if signalled:  # it came during validation: the epoch's checkpoint is written
                raise _interrupted(signalled, state.step, out)
    if stopping and watch is not None:
        result.stopped = watch.reason()
        say(f"pmapnet: early stop at step {state.step}: {result.stopped}; the checkpoint of this step is saved")
    result.step, result.epoch, result.history = state.step, state.epoch, state.history
    result.samples_per_s = total_rate_samples / total_rate_seconds if total_rate_seconds > 0 else float("nan")
    result.finished = True
    return result


def _pending_row(
    cfg: RunConfig, state: TrainState, batches_per_epoch: int, max_steps: float
) -> tuple[bool, bool] | None:
    """The metrics row a resumed run owes at its checkpoint's step, as ``(complete, validated)``: a signal
    checkpoints at once, before the validation due at that step (every ``train.val_every_steps``) or the
    row of the end of the budget; None when there is none (an epoch's end is done by the loop itself)."""
    if state.step == 0 or (state.history and state.history[-1]["step"] == state.step):
        return None
    if state.step >= max_steps:  # the budget ended at this step: its final row
        return state.batch_in_epoch >= batches_per_epoch, cfg.train.validates
    every = cfg.train.val_every_steps
    if every and state.step % every == 0 and 0 < state.batch_in_epoch < batches_per_epoch:
        return False, True
    return None


def _unused_parameters(
    model: Any, loss_fn: nn.Module, dataset: MapDataset, per_rank: int, device: torch.device, amp: bool
) -> list[str]:
    """The parameters one training forward of this run leaves without gradient (:func:`ddp.unused_parameters`),
    from a forward on a few samples that changes nothing: the RNG states and the batch-norm statistics are
    put back, and the graph is dropped unused. Every rank runs it (synchronised batch norm communicates)."""
    batch = default_collate([dataset[(0, i % len(dataset))] for i in range(max(per_rank, 2))])
    batch = {k: v.to(device) for k, v in batch.items()}
    rngs = rng_state()
    buffers = {name: b.detach().clone() for name, b in model.named_buffers()}
    was_training = model.training
    model.train()
    try:
        with autocast(device, amp):
            outputs = model(batch)
        outputs = {k: v.float() if v.is_floating_point() else v for k, v in outputs.items()}
        loss, _ = loss_fn(outputs, batch)
        return ddp.unused_parameters(model, loss)
    finally:
        with torch.no_grad():
            for name, b in model.named_buffers():
                b.copy_(buffers[name])
        model.train(was_training)
        set_rng_state(rngs)
