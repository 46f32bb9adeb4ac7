"""What a run directory is: its files, ``run.json``, the saved configuration, default names, and how a
configuration is resolved for a fresh run or for ``--resume`` (torch-free).

Run directory layout::

    RUN_DIR/config.toml     the resolved run configuration (the source of truth for the run's config)
    RUN_DIR/run.json        the run's kind and inputs: caches (path, grid, SD channels, sample digest),
                            world size, versions (the source of truth for the run's kind)
    RUN_DIR/checkpoint.pt   the latest checkpoint (:mod:`.checkpoint`; it embeds a copy of both, so that a
                            checkpoint file alone can be used where a run is expected)
    RUN_DIR/metrics.csv     one row per epoch (and one for a final partial epoch), :mod:`pmapnet.engine.history`
    RUN_DIR/steps.csv       one row every ``train.log_every`` steps: loss and its terms, gradient norm, lr, speed
    RUN_DIR/best.pt         the checkpoint of the best ``metrics.csv`` row by ``train.best_metric`` (when set)
    RUN_DIR/checkpoints/    kept checkpoints: ``epoch-EEE-step-SSSSSSS.pt`` (the last ``train.keep_last`` rows),
                            ``epoch-EEE.pt`` (every epoch's end, ``train.keep_every_epoch``)
    RUN_DIR/tb/             TensorBoard event files (``train.tensorboard``, when tensorboard is installed)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sdprior.atomicio import write_bytes_atomic, write_json_atomic

from ..config import RunConfig, differing_keys, load_config, read_toml, to_toml
from ..errors import ConfigError, RunError

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.toml"
RUN_INFO = "run.json"
METRICS = "metrics.csv"
STEPS = "steps.csv"
BEST = "best.pt"
SNAPSHOTS = "checkpoints"
TENSORBOARD = "tb"
RUN_FORMAT = "pmapnet-run"
#: the files a run writes (their atomic temporaries are ``.<name>.<random><suffix>``), and its lock
RUN_FILES = (CHECKPOINT, CONFIG, RUN_INFO, METRICS, STEPS, BEST)
#: the directories a run writes (kept checkpoints, TensorBoard events)
RUN_DIRS = (SNAPSHOTS, TENSORBOARD)
LOCK_NAME = ".lock"

#: config keys a resume may change (they do not change what is computed, or they extend the budget)
RESUMABLE_KEYS = frozenset(
    {
        "train.epochs",
        "train.max_steps",
        "train.workers",
        "train.threads",
        "train.device",
        "train.checkpoint_every",
        "train.checkpoint_minutes",
        "train.log_every",
        "train.val_batch_size",
        "train.val_every_epochs",
        "train.val_every_steps",
        "train.keep_last",
        "train.keep_every_epoch",
        "train.early_stop_patience",
        "train.early_stop_min_delta",
        "train.tensorboard",
        "data.verify",
    }
)

#: keys a run derives from its inputs rather than from the command (the cache's SD channels; a refine
#: run's [mae], adopted from its MAE run): a resumed command is not expected to repeat them
DERIVED_KEYS = ("model.sd_channels",)


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """The ``run.json`` of a run directory; :class:`~pmapnet.errors.RunError` when it is missing or unreadable."""
    path = Path(run_dir) / RUN_INFO
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{Path(run_dir)} has no {RUN_INFO}: it is not a pmapnet run directory") from None
    except (OSError, ValueError) as exc:
        raise RunError(f"{path} is damaged ({type(exc).__name__}); the run cannot be used") from None
    if not isinstance(info, dict) or info.get("format", RUN_FORMAT) != RUN_FORMAT:
        raise RunError(f"{path} is not a pmapnet run.json")
    return info


def write_run_info(run_dir: Path, kind: str, inputs: dict[str, Any], world_size: int, batch_size: int,
                   versions: dict[str, str]) -> None:  # fmt: skip
    """Write ``run.json`` (atomically)."""
    write_json_atomic(
        run_dir / RUN_INFO,
        {
            "format": RUN_FORMAT,
            "kind": kind,
            "inputs": inputs,
            "world_size": world_size,
            "per_rank_batch_size": batch_size // world_size,
            "versions": versions,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
    )


def read_run_config(run_dir: str | Path) -> RunConfig:
    """The run's ``config.toml``."""
    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise RunError(f"{Path(run_dir)} has no {CONFIG}: it is not a pmapnet run directory")
    return RunConfig.from_dict(read_toml(path), str(path))


def write_run_config(run_dir: Path, cfg: RunConfig, kind: str, sections: tuple[str, ...]) -> None:
    """Write ``config.toml`` (atomically): the base tables, those ``cfg`` sets, and ``sections`` (the kind's)."""
    used = cfg.used_sections()
    used = (*used, *(s for s in sections if s not in used))
    text = to_toml(cfg, f"pmapnet run configuration (resolved; a {kind!r} run)", used)
    write_bytes_atomic(run_dir / CONFIG, text.encode())


def default_run_dir(name: str) -> Path:
    """``runs/<name>-<YYYYmmdd-HHMMSS>`` (used when no output directory is given)."""
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def is_abandoned(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds only what a run that never wrote a checkpoint leaves (its own files, the
    lock, temporaries): a fresh run may reuse it."""
    if (run_dir / CHECKPOINT).exists():
        return False
    own = {*RUN_FILES, *RUN_DIRS, LOCK_NAME}
    return all(p.name in own or any(p.name.startswith(f".{n}.") for n in RUN_FILES) for p in run_dir.iterdir())


#: the names ``--checkpoint`` takes besides a path
CHECKPOINT_CHOICES = {"last": CHECKPOINT, "best": BEST}


def checkpoint_file(run_dir: Path, which: str | Path | None = None) -> Path:
    """The checkpoint of ``run_dir`` that ``which`` names: ``"last"`` (or None: ``checkpoint.pt``, the latest),
    ``"best"`` (``best.pt``), or a checkpoint file (a path as given, else a name in ``RUN_DIR`` or
    ``RUN_DIR/checkpoints``); a one-line RunError naming what the run has when it is not there."""
    name = CHECKPOINT_CHOICES.get(str(which if which is not None else "last"))
    if name is not None:
        path = run_dir / name
        if not path.is_file():
            why = (" (it was trained without train.best_metric, or has not validated yet)" if name == BEST
                   else "")  # fmt: skip
            raise RunError(f"run {run_dir} has no {name}{why}{_kept_hint(run_dir)}")
        return path
    given = Path(str(which))
    for path in (given, run_dir / given, run_dir / SNAPSHOTS / given):
        if path.is_file():
            return path
    raise RunError(f"checkpoint not found: {given}{_kept_hint(run_dir)}")


def kept_checkpoints(run_dir: Path) -> list[Path]:
    """The kept checkpoints of a run (``checkpoints/*.pt``), by name (epoch, then step)."""
    return sorted((run_dir / SNAPSHOTS).glob("epoch-*.pt"))


def _kept_hint(run_dir: Path) -> str:
    names = [n for n in (CHECKPOINT, BEST) if (run_dir / n).is_file()]
    names += [f"{SNAPSHOTS}/{p.name}" for p in kept_checkpoints(run_dir)]
    if not names:
        return ""
    shown = ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")
    return f"; it has {shown}"


def check_new_run_dir(out: Path) -> None:
    """A fresh run needs an absent or empty directory, or one a run left before its first checkpoint."""
    if out.exists() and (not out.is_dir() or not is_abandoned(out)):
        what = "holds a run" if (out / CHECKPOINT).exists() else "exists and holds other files"
        raise RunError(f"run directory {out} {what}; resume it, or choose another output directory")


def check_resumable(out: Path) -> None:
    """A run to resume has a checkpoint and a config."""
    if not (out / CHECKPOINT).is_file():
        what = "does not exist" if not out.exists() else f"has no {CHECKPOINT}"
        raise RunError(f"nothing to resume: run directory {out} {what}")
    if not (out / CONFIG).is_file():
        raise RunError(f"run directory {out} has no {CONFIG}; it cannot be resumed")


def resolve_config(
    config: RunConfig | str | Path | None,
    overrides: Mapping[str, Any],
    resume_dir: Path | None = None,
    derived: tuple[str, ...] = DERIVED_KEYS,
    tables: tuple[str, ...] | None = None,
) -> RunConfig:
    """The configuration of a run: defaults < ``config`` (a RunConfig or a TOML path) < ``overrides``
    (dotted keys; ``None`` values ignored).

    With ``resume_dir``, the run's own ``config.toml`` is the result, with the :data:`RESUMABLE_KEYS` the
    command gives (a larger budget, other workers or device). The command may repeat the run's own
    configuration — the same ``config`` and flags that started it, or its ``config.toml`` — but anything
    that resolves to another value of another key is refused, naming the keys that differ.
    ``derived``: keys the run took from its inputs, not compared (the command cannot know them);
    ``tables``: the tables the run uses (its kind's), the only ones compared (default: all)."""
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if resume_dir is None:
        base = config if isinstance(config, RunConfig) else load_config(config) if config is not None else RunConfig()
        return base.override(overrides)
    saved = read_run_config(resume_dir)
    if config is None:
        asked = saved.override(overrides, "the command")
    else:
        base = config if isinstance(config, RunConfig) else load_config(config)
        asked = base.override(overrides)
        # what the run derived from its inputs is not the command's to repeat
        asked = asked.override({k: saved.leaves()[k] for k in derived if k in saved.leaves()}, "the run")
        if saved.refine.enabled:
            asked = asked.override({"mae": saved.mae.to_dict()}, "the run")
    paths = {f"refine.{k}": os.path.abspath(v) for k, v in (("mae_run", asked.refine.mae_run),
                                                            ("init_sd", asked.refine.init_sd)) if v}  # fmt: skip
    asked = asked.override(paths, "the command")
    changed = differing_keys(saved, asked, ignore=RESUMABLE_KEYS)
    if tables is not None:
        changed = [k for k in changed if k.partition(".")[0] in tables]
    if changed:
        before, after = saved.leaves(), asked.leaves()
        shown = ", ".join(f"{k} = {before.get(k)!r} (asked: {after.get(k)!r})" for k in changed[:4])
        more = f" and {len(changed) - 4} more" if len(changed) > 4 else ""
        raise ConfigError(
            f"run {resume_dir} was trained with {shown}{more}; a resume continues it as it was (drop what changes "
            "it, or start a new run in another directory)",
            key=changed[0],
        )
    return saved.override({k: v for k, v in asked.leaves().items() if k in RESUMABLE_KEYS}, "the command")
