"""The training tables of a run configuration: ``[data]``, ``[optim]``, ``[train]``, ``[refine]``. Torch-free."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar

from . import fields as f

#: values of ``refine.input``: what the MAE reads from the SD model
REFINE_INPUTS: tuple[str, ...] = ("logits", "probabilities")

#: values of ``train.device``
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")

#: values of ``train.best_mode``: ``auto`` is ``min`` for a loss column and ``max`` for any other
BEST_MODES: tuple[str, ...] = ("auto", "max", "min")

#: what ``train.best_metric`` may name: a ``metrics.csv`` column (``pmapnet.engine.history``); which of
#: the ``val_*`` columns a run has depends on its kind and grid (checked when the run starts)
BEST_METRIC_PATTERN = re.compile(r"train_loss|val_[A-Za-z0-9_.\-]+")


@dataclass(frozen=True)
class DataConfig(f.Table):
    """Data settings.

    ``range_m`` (forward, lateral metres) and ``resolution`` (m/px): the ego grid the configuration is
    sized for; when set, the caches must have this grid (``None``: whatever grid the caches have).
    ``sd_noise_xy_m`` / ``sd_noise_yaw_deg``: online SD misalignment augmentation of the training set
    (0 = the cached SD rasters as they are): each epoch every training sample's SD raster is drawn again
    from the cache's SD-map store at its pose perturbed by fresh Gaussian noise of these standard
    deviations (ego-frame metres, degrees; seed ``train.seed + epoch``, see :class:`sdprior.PoseNoise`).
    Validation always uses the cached rasters. ``verify``: check every chunk of the caches a run or an
    evaluation reads against its manifest's sha256 when it opens them (``sdprior cache verify``; about
    0.75 s per 640 MB), so a damaged chunk of the right size is refused instead of trained on.
    ``max_points``: LiDAR points per sample the loader passes a BEV source that reads them (``lidar``),
    after cropping to the grid: a larger cloud keeps a seeded uniform subsample across its sweeps
    (:mod:`pmapnet.data.points`; P-MapNet: 81,920, its first ones); 0 = all.
    """

    TABLE: ClassVar[str] = "data"

    range_m: tuple[float, float] | None = None
    resolution: float | None = None
    sd_noise_xy_m: float = 0.0
    sd_noise_yaw_deg: float = 0.0
    verify: bool = True
    max_points: int = 81920

    def __post_init__(self) -> None:
        if self.range_m is not None:
            values = self.range_m
            if not (isinstance(values, (list, tuple)) and len(values) == 2 and all(map(f.is_positive, values))):
                raise f.fail(self, "range_m", f"must be two positive numbers (metres); got {self.range_m!r}")
            f.setfield(self, "range_m", (float(values[0]), float(values[1])))
        if self.resolution is not None:
            f.setfield(self, "resolution", f.positive_float(self, "resolution"))
        f.setfield(self, "sd_noise_xy_m", f.non_negative_float(self, "sd_noise_xy_m"))
        f.setfield(self, "sd_noise_yaw_deg", f.non_negative_float(self, "sd_noise_yaw_deg"))
        f.boolean(self, "verify")
        f.setfield(self, "max_points", f.non_negative_int(self, "max_points"))

    @property
    def online_noise(self) -> bool:
        """True when training SD rasters are re-drawn with fresh noise each epoch."""
        return self.sd_noise_xy_m > 0 or self.sd_noise_yaw_deg > 0


@dataclass(frozen=True)
class OptimConfig(f.Table):
    """Optimiser: Adam (``lr``, ``weight_decay``), StepLR (×``gamma`` every ``step_size`` epochs), and
    gradient-norm clipping at ``grad_clip`` (0 = off).

    ``warmup_steps``: a linear learning-rate warm-up over the first N optimiser steps (0 = off), on top
    of the StepLR schedule: step k (1-based) uses ``lr_steplr × (f + (1 - f) × k / N)`` for k < N, with
    ``f = warmup_start_factor`` in [0, 1) (0: the first step takes ``lr / N``), and ``lr_steplr`` from step N
    on. A function of the step count alone, so it is exact across ``--resume``.

    Defaults are P-MapNet's: Adam lr 5e-4, weight decay 1e-7, clip 5.0. Its train.py hard-codes
    ``StepLR(step_size=3, gamma=0.1)`` (its configs' ``steplr=10`` is unused); here both are configurable,
    with the hard-coded values as defaults. The scheduler steps once per epoch, as the reference does.
    """

    TABLE: ClassVar[str] = "optim"

    lr: float = 5e-4
    weight_decay: float = 1e-7
    step_size: int = 3
    gamma: float = 0.1
    grad_clip: float = 5.0
    warmup_steps: int = 0
    warmup_start_factor: float = 0.0

    def __post_init__(self) -> None:
        f.setfield(self, "lr", f.positive_float(self, "lr"))
        f.setfield(self, "weight_decay", f.non_negative_float(self, "weight_decay"))
        f.setfield(self, "step_size", f.positive_int(self, "step_size"))
        f.setfield(self, "gamma", f.positive_float(self, "gamma"))
        f.setfield(self, "grad_clip", f.non_negative_float(self, "grad_clip"))
        f.setfield(self, "warmup_steps", f.non_negative_int(self, "warmup_steps"))
        f.setfield(self, "warmup_start_factor", f.float_in(self, "warmup_start_factor", 0.0, 1.0, high_open=True))
        if self.warmup_start_factor and not self.warmup_steps:
            raise f.fail(self, "warmup_start_factor", "is set but optim.warmup_steps is 0 (no warm-up)")


@dataclass(frozen=True)
class TrainConfig(f.Table):
    """Training loop.

    Training stops after ``epochs`` epochs or ``max_steps`` optimiser steps, whichever comes first
    (0 = no limit; not both 0). ``batch_size`` is the GLOBAL batch: with ``W`` distributed processes each
    takes ``batch_size / W`` samples a step (it must divide), so a run gives the same result on any
    number of processes. ``val_batch_size``: samples per forward in validation (per process).
    ``checkpoint_every``: also checkpoint every N steps (0: only at the end of each epoch);
    ``checkpoint_minutes``: also checkpoint when this many minutes have passed since the last checkpoint
    (0: off), so that a crash in a long first epoch does not lose it. A SIGINT or SIGTERM checkpoints
    the current step before the run stops.
    ``log_every``: a row of ``steps.csv`` every N steps (loss and its terms, gradient norm, lr, speed;
    0: none). ``workers``: DataLoader worker processes (0: load in the training process). ``threads``: torch CPU
    threads (0: torch's default). ``device``: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
    ``amp``: bfloat16 autocast on CUDA (ignored on CPU, which trains in float32).

    Validation: every ``val_every_epochs`` epochs (at the epoch's end) and every ``val_every_steps``
    optimiser steps (mid-epoch; 0 = off; both 0: no validation), and always at the end of the budget
    when either is on. Each validation and each epoch end is a row of ``metrics.csv`` (an epoch end
    without validation has empty ``val_*`` columns) and writes ``checkpoint.pt``.

    What a run keeps besides ``checkpoint.pt``: ``best_metric``, a ``metrics.csv`` column (``val_miou``,
    ``val_iou_divider``, ``val_miou_0-30``, ``val_miou_S``, ``val_masked_miou``, ``train_loss`` ...; ``""``:
    none), whose best row so far is kept as ``best.pt`` (``best_mode``: ``max``, ``min``, or ``auto`` = ``min``
    for a loss, else ``max``); ``keep_last``: the checkpoints of the last K rows, as
    ``checkpoints/epoch-EEE-step-SSSSSSS.pt`` (0: none); ``keep_every_epoch``: the checkpoint of every
    epoch's end as ``checkpoints/epoch-EEE.pt``, never removed (P-MapNet's one file per epoch). All are
    hard links of (or, where links are not possible, copies of) the checkpoint written at that row.
    Early stopping: ``early_stop_patience`` > 0 stops the run after that many validations in a row
    without an improvement of ``best_metric`` by more than ``early_stop_min_delta`` (0 = off).
    ``tensorboard``: write TensorBoard event files (``RUN/tb/``: the scalars of ``steps.csv`` and
    ``metrics.csv``) when the ``tensorboard`` package is installed (``pip install 'sdprior[tensorboard]'``).
    """

    TABLE: ClassVar[str] = "train"

    epochs: int = 30
    max_steps: int = 0
    batch_size: int = 4
    val_batch_size: int = 4
    seed: int = 0
    checkpoint_every: int = 0
    checkpoint_minutes: float = 10.0
    log_every: int = 10
    workers: int = 0
    threads: int = 0
    device: str = "auto"
    amp: bool = True
    val_every_epochs: int = 1
    val_every_steps: int = 0
    best_metric: str = ""
    best_mode: str = "auto"
    keep_last: int = 0
    keep_every_epoch: bool = False
    early_stop_patience: int = 0
    early_stop_min_delta: float = 0.0
    tensorboard: bool = True

    def __post_init__(self) -> None:
        for name in ("epochs", "max_steps", "seed", "checkpoint_every", "log_every", "workers", "threads",
                     "val_every_epochs", "val_every_steps", "keep_last", "early_stop_patience"):  # fmt: skip
            f.setfield(self, name, f.non_negative_int(self, name))
        for name in ("batch_size", "val_batch_size"):
            f.setfield(self, name, f.positive_int(self, name))
        f.setfield(self, "checkpoint_minutes", f.non_negative_float(self, "checkpoint_minutes"))
        f.setfield(self, "early_stop_min_delta", f.non_negative_float(self, "early_stop_min_delta"))
        if self.epochs == 0 and self.max_steps == 0:
            raise f.fail(self, "epochs", "and train.max_steps are both 0; set a training budget")
        f.choice(self, "device", DEVICES)
        for name in ("amp", "keep_every_epoch", "tensorboard"):
            f.boolean(self, name)
        self._check_best()

    def _check_best(self) -> None:
        metric = f.text(self, "best_metric", "a metrics.csv column name (a string)")
        f.choice(self, "best_mode", BEST_MODES)
        if metric and not BEST_METRIC_PATTERN.fullmatch(metric):
            raise f.fail(
                self, "best_metric", f"{metric!r} is not a metrics.csv column; use e.g. val_miou, val_iou_divider, "
                "val_miou_S, val_masked_miou or train_loss",
            )  # fmt: skip
        if not metric:
            for name, unset in (("best_mode", "auto"), ("early_stop_patience", 0)):
                if getattr(self, name) != unset:
                    raise f.fail(self, name, "is set but train.best_metric is not: it needs the metric to watch")
        if self.early_stop_min_delta and not self.early_stop_patience:
            raise f.fail(self, "early_stop_min_delta", "is set but train.early_stop_patience is 0 (no early stopping)")
        if metric.startswith("val_") and not self.validates:
            raise f.fail(
                self, "best_metric", f"is {metric!r} but validation is off (train.val_every_epochs and "
                "train.val_every_steps are 0)",
            )  # fmt: skip

    @property
    def validates(self) -> bool:
        """Whether the run validates at all."""
        return bool(self.val_every_epochs or self.val_every_steps)

    @property
    def goal(self) -> str:
        """``max`` or ``min``: which way ``best_metric`` improves."""
        if self.best_mode != "auto":
            return self.best_mode
        return "min" if self.best_metric.endswith("loss") else "max"


@dataclass(frozen=True)
class RefineConfig(f.Table):
    """The HD-prior refinement of a ``refine`` run (S+H; MODEL_REFERENCE.md "HD prior").

    ``mae_run``: the MAE pre-training run directory (or its ``checkpoint.pt``) whose MAE weights
    initialise the refinement head; ``""``: not a refine run. Only a fresh run reads it: the refine
    run's own checkpoint holds both parts afterwards (it records the path, it never needs it again).
    ``freeze_sd``: train the MAE head only, the SD model kept fixed in eval mode (the reference's
    ``freeze_backbone``). ``input``: what the MAE sees of the SD model's segmentation, ``logits`` (the
    reference code: raw logits) or ``probabilities`` (the paper's text: soft-max over the 4 channels).
    ``init_sd``: an SD run directory (or checkpoint) whose weights initialise the SD model (the
    reference's ``modelf_map``); ``""``: the SD model starts from its seeded initialisation.
    """

    TABLE: ClassVar[str] = "refine"

    mae_run: str = ""
    freeze_sd: bool = False
    input: str = "logits"
    init_sd: str = ""

    def __post_init__(self) -> None:
        for name in ("mae_run", "init_sd"):
            f.text(self, name, "a path (a string)")
        f.boolean(self, "freeze_sd")
        f.choice(self, "input", REFINE_INPUTS)
        if not self.mae_run and (self.freeze_sd or self.init_sd or self.input != "logits"):
            what = "freeze_sd" if self.freeze_sd else "init_sd" if self.init_sd else "input"
            raise f.fail(self, what, "is set but refine.mae_run is not: it applies to refine runs only")

    @property
    def enabled(self) -> bool:
        """Whether the run refines with an MAE (``mae_run`` set)."""
        return bool(self.mae_run)
