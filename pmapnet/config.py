"""The run configuration: what ``pmapnet train`` trains, as one TOML file.

A run configuration has seven tables; every key is optional (defaults below and in the model/loss
configs), an unknown table or key is an error that names it::

    [model]   # pmapnet.models.config.ModelConfig: fusion, variant, bev_source, bev_channels, ...
    [loss]    # pmapnet.losses.LossConfig: seg ("bce" | "focal" | "weighted-ce"), weights
    [data]    # DataConfig: the grid expected of the caches, online SD misalignment augmentation
    [optim]   # OptimConfig: Adam lr / weight decay, StepLR step / gamma, gradient clipping
    [train]   # TrainConfig: epochs or steps, batch size, seed, checkpoints, workers, device
    [mae]     # pmapnet.models.config.MAEConfig: the HD-prior masked autoencoder; [mae.mask] its masking
    [refine]  # RefineConfig: the MAE pre-training run to refine with, freezing, the refinement input

``[mae]`` and ``[refine]`` matter to the HD prior only: ``pmapnet pretrain-mae`` trains ``[mae]``
(with ``[loss]``, ``[optim]``, ``[train]``, ``[data]``; ``[model]`` is unused), and ``pmapnet train`` with
``refine.mae_run`` set (``--refine RUN``) trains the SD model of ``[model]`` followed by the MAE of that
pre-training run (its ``[mae]`` replaces this one: the weights fix the architecture).

``pmapnet train`` resolves the configuration as defaults < ``--config FILE.toml`` < flags, sets
``model.sd_channels`` from the cache, and saves the result in the run directory as ``config.toml``
(which ``--config`` reads back as it is).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sdprior.errors import first_line

from .errors import ConfigError
from .losses import LossConfig
from .models.config import MAEConfig, ModelConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: tables of a run configuration, in file order
SECTIONS = ("model", "loss", "data", "optim", "train", "mae", "refine")

#: the tables every saved run configuration writes ([mae] / [refine] are written when used or set)
BASE_SECTIONS = SECTIONS[:5]

#: values of ``refine.input`` (as :data:`pmapnet.models.refine.REFINE_INPUTS`; kept here torch-free)
REFINE_INPUTS = ("logits", "probabilities")

#: values of ``train.device``
DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class DataConfig:
    """Data settings.

    ``range_m`` (forward, lateral metres) and ``resolution`` (m/px): the ego grid the configuration is
    sized for; when set, the caches must have this grid (``None``: whatever grid the caches have).
    ``sd_noise_xy_m`` / ``sd_noise_yaw_deg``: online SD misalignment augmentation of the training set
    (0 = the cached SD rasters as they are): each epoch every training sample's SD raster is drawn again
    from the cache's SD-map store at its pose perturbed by fresh Gaussian noise of these standard
    deviations (ego-frame metres, degrees; seed ``train.seed + epoch``, see :class:`sdprior.PoseNoise`).
    Validation always uses the cached rasters.
    """

    range_m: tuple[float, float] | None = None
    resolution: float | None = None
    sd_noise_xy_m: float = 0.0
    sd_noise_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.range_m is not None:
            values = _sequence("data.range_m", self.range_m)
            if len(values) != 2 or not all(_is_positive(v) for v in values):
                raise ConfigError(f"data.range_m must be two positive numbers (metres); got {self.range_m!r}")
            object.__setattr__(self, "range_m", (float(values[0]), float(values[1])))
        if self.resolution is not None:
            object.__setattr__(self, "resolution", _positive("data.resolution", self.resolution))
        object.__setattr__(self, "sd_noise_xy_m", _non_negative("data.sd_noise_xy_m", self.sd_noise_xy_m))
        object.__setattr__(self, "sd_noise_yaw_deg", _non_negative("data.sd_noise_yaw_deg", self.sd_noise_yaw_deg))

    @property
    def online_noise(self) -> bool:
        """True when training SD rasters are re-drawn with fresh noise each epoch."""
        return self.sd_noise_xy_m > 0 or self.sd_noise_yaw_deg > 0


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser: Adam (``lr``, ``weight_decay``), StepLR (×``gamma`` every ``step_size`` epochs), and
    gradient-norm clipping at ``grad_clip`` (0 = off).

    Defaults are P-MapNet's: Adam lr 5e-4, weight decay 1e-7, clip 5.0. Its train.py hard-codes
    ``StepLR(step_size=3, gamma=0.1)`` (its configs' ``steplr=10`` is unused); here both are configurable,
    with the hard-coded values as defaults. The scheduler steps once per epoch, as the reference does.
    """

    lr: float = 5e-4
    weight_decay: float = 1e-7
    step_size: int = 3
    gamma: float = 0.1
    grad_clip: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "lr", _positive("optim.lr", self.lr))
        object.__setattr__(self, "weight_decay", _non_negative("optim.weight_decay", self.weight_decay))
        object.__setattr__(self, "step_size", _positive_int("optim.step_size", self.step_size))
        object.__setattr__(self, "gamma", _positive("optim.gamma", self.gamma))
        object.__setattr__(self, "grad_clip", _non_negative("optim.grad_clip", self.grad_clip))


@dataclass(frozen=True)
class TrainConfig:
    """Training loop.

    Training stops after ``epochs`` epochs or ``max_steps`` optimiser steps, whichever comes first
    (0 = no limit; not both 0). ``batch_size`` is the GLOBAL batch: with ``W`` distributed processes each
    takes ``batch_size / W`` samples a step (it must divide), so a run gives the same result on any
    number of processes. ``val_batch_size``: samples per forward in validation (per process).
    ``checkpoint_every``: also checkpoint every N steps (0: only at the end of each epoch).
    ``workers``: DataLoader worker processes (0: load in the training process). ``threads``: torch CPU
    threads (0: torch's default). ``device``: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
    ``amp``: bfloat16 autocast on CUDA (ignored on CPU, which trains in float32).
    """

    epochs: int = 30
    max_steps: int = 0
    batch_size: int = 4
    val_batch_size: int = 4
    seed: int = 0
    checkpoint_every: int = 0
    workers: int = 0
    threads: int = 0
    device: str = "auto"
    amp: bool = True

    def __post_init__(self) -> None:
        for name in ("epochs", "max_steps", "seed", "checkpoint_every", "workers", "threads"):
            object.__setattr__(self, name, _non_negative_int(f"train.{name}", getattr(self, name)))
        for name in ("batch_size", "val_batch_size"):
            object.__setattr__(self, name, _positive_int(f"train.{name}", getattr(self, name)))
        if self.epochs == 0 and self.max_steps == 0:
            raise ConfigError(
                "train.epochs and train.max_steps are both 0; set a training budget (--epochs or --max-steps)"
            )
        if self.device not in DEVICES:
            raise ConfigError(f"train.device must be one of {', '.join(DEVICES)}; got {self.device!r}")
        if not isinstance(self.amp, bool):
            raise ConfigError(f"train.amp must be true or false; got {self.amp!r}")


@dataclass(frozen=True)
class RefineConfig:
    """The HD-prior refinement of ``pmapnet train --refine`` (S+H; MODEL_REFERENCE.md "HD prior").

    ``mae_run``: the ``pmapnet pretrain-mae`` run directory (or its ``checkpoint.pt``) whose MAE weights
    initialise the refinement head; ``""``: not a refine run. Only a fresh run reads it: the refine
    run's own checkpoint holds both parts afterwards (it records the path, it never needs it again).
    ``freeze_sd``: train the MAE head only, the SD model kept fixed in eval mode (the reference's
    ``freeze_backbone``). ``input``: what the MAE sees of the SD model's segmentation, ``logits`` (the
    reference code: raw logits) or ``probabilities`` (the paper's text: soft-max over the 4 channels).
    ``init_sd``: an SD run directory (or checkpoint) whose weights initialise the SD model (the
    reference's ``modelf_map``); ``""``: the SD model starts from its seeded initialisation.
    """

    mae_run: str = ""
    freeze_sd: bool = False
    input: str = "logits"
    init_sd: str = ""

    def __post_init__(self) -> None:
        for name in ("mae_run", "init_sd"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"refine.{name} must be a path (a string); got {getattr(self, name)!r}")
        if not isinstance(self.freeze_sd, bool):
            raise ConfigError(f"refine.freeze_sd must be true or false; got {self.freeze_sd!r}")
        if self.input not in REFINE_INPUTS:
            raise ConfigError(f"refine.input: unknown value {self.input!r}; use one of: {', '.join(REFINE_INPUTS)}")
        if not self.mae_run and (self.freeze_sd or self.init_sd or self.input != "logits"):
            what = "freeze_sd" if self.freeze_sd else "init_sd" if self.init_sd else "input"
            raise ConfigError(
                f"refine.{what} is set but refine.mae_run is not: it applies to refine runs only (--refine MAE_RUN)"
            )

    @property
    def enabled(self) -> bool:
        """Whether the run refines with an MAE (``mae_run`` set)."""
        return bool(self.mae_run)


_SECTION_TYPES: dict[str, type] = {
    "model": ModelConfig,
    "loss": LossConfig,
    "data": DataConfig,
    "optim": OptimConfig,
    "train": TrainConfig,
    "mae": MAEConfig,
    "refine": RefineConfig,
}


@dataclass(frozen=True)
class RunConfig:
    """A whole run configuration (see the module docstring)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    mae: MAEConfig = field(default_factory=MAEConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    def to_dict(self) -> dict[str, Any]:
        """``{section: {key: value}}``, JSON/TOML-ready (nested model tables stay nested)."""
        return {
            "model": _plain(self.model.to_dict()),
            "loss": _plain(self.loss.to_dict()),
            "data": _plain(dataclasses.asdict(self.data)),
            "optim": _plain(dataclasses.asdict(self.optim)),
            "train": _plain(dataclasses.asdict(self.train)),
            "mae": _plain(self.mae.to_dict()),
            "refine": _plain(dataclasses.asdict(self.refine)),
        }

    def used_sections(self) -> tuple[str, ...]:
        """The tables a saved configuration writes: the five base tables, plus ``[mae]`` and ``[refine]``
        when they are set (not their defaults) or the run uses them (a refine run)."""
        extra = []
        if self.refine.enabled or self.mae != MAEConfig():
            extra.append("mae")
        if self.refine != RefineConfig():
            extra.append("refine")
        return (*BASE_SECTIONS, *extra)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "config") -> RunConfig:
        """Validate ``data`` (missing tables/keys take defaults); unknown tables or keys raise
        :class:`~pmapnet.errors.ConfigError` naming them (``source`` prefixes the message)."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: a run configuration is a table of tables ({', '.join(SECTIONS)})")
        unknown = [k for k in data if k not in _SECTION_TYPES]
        if unknown:
            raise ConfigError(
                f"{source}: unknown config section [{unknown[0]}] (known: {', '.join(f'[{s}]' for s in SECTIONS)})"
            )
        parts: dict[str, Any] = {}
        for name, kind in _SECTION_TYPES.items():
            table = data.get(name, {})
            if not isinstance(table, Mapping):
                raise ConfigError(f"{source}: [{name}] must be a table of keys; got {table!r}")
            _check_keys(kind, table, name, source)
            try:
                if hasattr(kind, "from_dict"):
                    parts[name] = kind.from_dict(dict(table))
                else:
                    parts[name] = kind(**{k: _tuple_lists(v) for k, v in table.items()})
            except ConfigError as exc:
                raise ConfigError(f"{source}: {first_line(exc)}") from None
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{source}: [{name}] {first_line(exc)}") from None
        return cls(**parts)

    def override(self, values: Mapping[str, Any], source: str = "flags") -> RunConfig:
        """A copy with dotted keys replaced (``{"model.fusion": "none", "train.batch_size": 8}``), validated;
        ``None`` values are ignored."""
        data = self.to_dict()
        for key, value in values.items():
            if value is None:
                continue
            *path, last = key.split(".")
            table = data
            for part in path:
                table = table.setdefault(part, {})
            table[last] = value
        return RunConfig.from_dict(data, source)


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a run configuration TOML file."""
    return RunConfig.from_dict(read_toml(path), str(path))


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML file (:class:`~pmapnet.errors.ConfigError` when unreadable or not TOML)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {first_line(exc)}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {first_line(exc)}") from None


def to_toml(cfg: RunConfig, header: str = "pmapnet run configuration", sections: tuple[str, ...] | None = None) -> str:
    """``cfg`` as TOML text that :func:`load_config` reads back to an equal configuration
    (keys whose value is ``None`` are written as comments and read back as their default, ``None``).
    ``sections``: the tables to write (default :meth:`RunConfig.used_sections`; a table left out reads
    back as its defaults, so the default choice loses nothing)."""
    lines = [f"# {header}"]
    data = cfg.to_dict()
    wanted = cfg.used_sections() if sections is None else sections
    for section in SECTIONS:
        if section in wanted:
            _table(lines, section, data[section])
    return "\n".join(lines) + "\n"


# -- helpers ----------------------------------------------------------------------------------------------


def _check_keys(kind: type, table: Mapping[str, Any], prefix: str, source: str) -> None:
    """Unknown keys of a dataclass table (and of nested dataclass tables) -> ConfigError naming the key."""
    if not dataclasses.is_dataclass(kind):
        return
    known = {f.name: f for f in dataclasses.fields(kind)}
    for key, value in table.items():
        f = known.get(key)
        if f is None:
            raise ConfigError(
                f"{source}: unknown config key {prefix}.{key} (known in [{prefix}]: {', '.join(sorted(known))})"
            )
        default = _default(f)
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            _check_keys(type(default), value, f"{prefix}.{key}", source)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _plain(value: Any) -> Any:
    """Tuples -> lists, nested dataclasses -> dicts (for TOML/JSON)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _tuple_lists(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _table(lines: list[str], name: str, table: Mapping[str, Any]) -> None:
    lines.append("")
    lines.append(f"[{name}]")
    nested = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            nested.append((key, value))
        elif value is None:
            lines.append(f"# {key}: not set")
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in nested:
        _table(lines, f"{name}.{key}", value)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {value!r} ({type(value).__name__}) to TOML")


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_positive(value: object) -> bool:
    return _is_number(value) and math.isfinite(float(value)) and float(value) > 0  # type: ignore[arg-type]


def _positive(name: str, value: object) -> float:
    if not _is_positive(value):
        raise ConfigError(f"{name} must be a positive number; got {value!r}")
    return float(value)  # type: ignore[arg-type]


def _non_negative(name: str, value: object) -> float:
    if not (_is_number(value) and math.isfinite(float(value)) and float(value) >= 0):  # type: ignore[arg-type]
        raise ConfigError(f"{name} must be a number >= 0; got {value!r}")
    return float(value)  # type: ignore[arg-type]


def _positive_int(name: str, value: object) -> int:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise ConfigError(f"{name} must be a positive integer; got {value!r}")
    return value


def _non_negative_int(name: str, value: object) -> int:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
        raise ConfigError(f"{name} must be an integer >= 0; got {value!r}")
    return value


def _sequence(name: str, value: object) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{name} must be a list of numbers; got {value!r}")
    return list(value)
