"""The run configuration: what a run trains, as one TOML file (:class:`RunConfig`). Torch-free.

A run configuration has seven tables; every key is optional (defaults in each table's class), an
unknown table or key is an error that names it::

    [model]   # ModelConfig: fusion, variant, bev_source, bev_channels, ...; [model.observed]
    [loss]    # LossConfig: seg ("bce" | "focal" | "weighted-ce"), weights
    [data]    # DataConfig: the grid expected of the caches, online SD misalignment augmentation
    [optim]   # OptimConfig: Adam lr / weight decay, StepLR step / gamma, gradient clipping
    [train]   # TrainConfig: epochs or steps, batch size, seed, checkpoints, workers, device
    [mae]     # MAEConfig: the HD-prior masked autoencoder; [mae.mask] its masking
    [refine]  # RefineConfig: the MAE pre-training run to refine with, freezing, the refinement input

Which tables a run uses depends on its kind (:mod:`pmapnet.runs.kinds`): an MAE pre-training run
trains ``[mae]`` (``[model]`` is unused); a refine run (``refine.mae_run`` set) trains ``[model]``
followed by the MAE of that pre-training run, whose ``[mae]`` replaces this one.

A run resolves its configuration as defaults < a TOML file < dotted overrides (the command's flags),
takes ``model.sd_channels`` from the cache, and saves the result in the run directory as
``config.toml`` (:func:`to_toml`; :func:`load_config` reads it back to an equal configuration).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sdprior.errors import first_line

from ..errors import ConfigError
from .fields import Table
from .loss import LossConfig
from .mae import MAEConfig
from .model import ModelConfig
from .training import DataConfig, OptimConfig, RefineConfig, TrainConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: tables of a run configuration, in file order, and their classes
TABLES: dict[str, type[Table]] = {
    "model": ModelConfig,
    "loss": LossConfig,
    "data": DataConfig,
    "optim": OptimConfig,
    "train": TrainConfig,
    "mae": MAEConfig,
    "refine": RefineConfig,
}
SECTIONS: tuple[str, ...] = tuple(TABLES)

#: the tables every saved run configuration writes ([mae] / [refine] are written when used or set)
BASE_SECTIONS = SECTIONS[:5]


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
        """``{table: {key: value}}``, JSON/TOML-ready (nested tables stay nested)."""
        return {name: getattr(self, name).to_dict() for name in TABLES}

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
        """Validate ``data`` (missing tables/keys take defaults); an unknown table or key, or a bad value,
        raises :class:`~pmapnet.errors.ConfigError` naming the key, its message prefixed by ``source``."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: a run configuration is a table of tables ({', '.join(SECTIONS)})")
        unknown = [k for k in data if k not in TABLES]
        if unknown:
            raise ConfigError(
                f"{source}: unknown config section [{unknown[0]}] (known: {', '.join(f'[{s}]' for s in SECTIONS)})"
            )
        parts: dict[str, Any] = {}
        for name, table in TABLES.items():
            try:
                parts[name] = table.from_dict(data.get(name, {}))
            except ConfigError as exc:
                raise ConfigError(f"{source}: {first_line(exc)}", key=exc.key) from None
            except TypeError as exc:  # a value of a type the dataclass cannot take at all
                raise ConfigError(f"{source}: [{name}] {first_line(exc)}", key=name) from None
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

    def leaves(self) -> dict[str, Any]:
        """Every key as ``{"table.key": value}`` (nested tables flattened: ``"mae.mask.mode"``)."""
        return flatten(self.to_dict())


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def differing_keys(a: RunConfig, b: RunConfig, ignore: frozenset[str] = frozenset()) -> list[str]:
    """The dotted keys whose values differ between ``a`` and ``b`` (sorted), except those in ``ignore``."""
    la, lb = a.leaves(), b.leaves()
    return sorted(k for k in set(la) | set(lb) if k not in ignore and la.get(k) != lb.get(k))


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
