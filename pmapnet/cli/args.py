"""The ``pmapnet`` command line's vocabulary: argument types, the ONE table of flags that set config keys
(:data:`CONFIG_FLAGS`), and the mapping of library messages (which name config keys and parameters) back
to the flags a user typed. Torch-free."""

from __future__ import annotations

import argparse
import math
import re
import sys
from typing import Any

from ..errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: per command, the flags that set run-configuration keys: argparse dest -> (flag, the keys it sets)
CONFIG_FLAGS: dict[str, dict[str, tuple[str, tuple[str, ...]]]] = {
    "train": {
        "fusion": ("--fusion", ("model.fusion",)),
        "bev": ("--bev", ("model.bev_source",)),
        "variant": ("--variant", ("model.variant",)),
        "seed": ("--seed", ("train.seed", "model.seed")),
        "sd_noise_xy": ("--sd-noise-xy", ("data.sd_noise_xy_m",)),
        "sd_noise_yaw": ("--sd-noise-yaw", ("data.sd_noise_yaw_deg",)),
        "sd_dropout": ("--sd-dropout", ("model.sd_dropout",)),
        "sd_input": ("--sd-input", ("model.sd_input",)),
        "refine": ("--refine", ("refine.mae_run",)),
        "freeze_sd": ("--freeze-sd", ("refine.freeze_sd",)),
        "init_sd": ("--init-sd", ("refine.init_sd",)),
        "refine_input": ("--refine-input", ("refine.input",)),
    },
    "pretrain-mae": {
        "mask": ("--mask", ("mae.mask.mode",)),
        "ratio": ("--ratio", ("mae.mask.ratio",)),
        "variant": ("--variant", ("mae.variant",)),
        "seed": ("--seed", ("train.seed", "mae.mask.seed")),
    },
}
#: the training-loop flags both training commands share
LOOP_FLAGS: dict[str, tuple[str, tuple[str, ...]]] = {
    "batch_size": ("--batch-size", ("train.batch_size",)),
    "workers": ("--workers", ("train.workers",)),
    "threads": ("--threads", ("train.threads",)),
    "device": ("--device", ("train.device",)),
    "checkpoint_every": ("--checkpoint-every", ("train.checkpoint_every",)),
    "checkpoint_minutes": ("--checkpoint-minutes", ("train.checkpoint_minutes",)),
    "verify": ("--no-verify", ("data.verify",)),
    "lr": ("--lr", ("optim.lr",)),
    "amp": ("--amp/--no-amp", ("train.amp",)),
    "epochs": ("--epochs", ("train.epochs",)),
    "max_steps": ("--max-steps", ("train.max_steps",)),
    "val_every_epochs": ("--val-every-epochs", ("train.val_every_epochs",)),
    "val_every_steps": ("--val-every-steps", ("train.val_every_steps",)),
    "best_metric": ("--best-metric", ("train.best_metric",)),
    "keep_last": ("--keep-last", ("train.keep_last",)),
    "early_stop_patience": ("--early-stop-patience", ("train.early_stop_patience",)),
    "warmup_steps": ("--warmup-steps", ("optim.warmup_steps",)),
    "tensorboard": ("--tensorboard/--no-tensorboard", ("train.tensorboard",)),
}
for _table in CONFIG_FLAGS.values():
    _table.update(LOOP_FLAGS)

#: parameters of library functions (not config keys) -> flags, for every command
PARAMETER_FLAGS: dict[str, str] = {
    "range_m": "--range",
    "resolution": "--res",
    "sd": "--sd",
    "shift": "--shift-m/--shift-yaw",
    "device": "--device",
    "train_bev_dir": "--train-bev",
    "val_bev_dir": "--val-bev",
    "bev_dir": "--bev-dir",
    "png_limit": "--png-limit",
}


def overrides(command: str, args: argparse.Namespace) -> dict[str, Any]:
    """The dotted config overrides the given flags of ``command`` set (flags not given are left out), then
    each ``--set KEY=VALUE``. A budget flag sets one budget and clears the other (``--epochs N``:
    ``train.max_steps = 0``). A key that a flag and a ``--set`` give different values is refused."""
    out: dict[str, Any] = {}
    for dest, (_, keys) in CONFIG_FLAGS[command].items():
        value = getattr(args, dest, None)
        if value is not None:
            out.update(dict.fromkeys(keys, value))
    if getattr(args, "epochs", None) is not None:
        out["train.max_steps"] = 0
    if getattr(args, "max_steps", None) is not None:
        out["train.epochs"] = 0
    for key, value in getattr(args, "set", None) or []:
        if key in out and out[key] != value:
            raise ConfigError(f"--set {key}={value!r} contradicts another flag that sets {key} = {out[key]!r}", key=key)
        out[key] = value
    return out


def assignment(text: str) -> tuple[str, Any]:
    """An argparse type: ``section.key=value`` (``--set``), the value read as a TOML value (``3``, ``1e-3``,
    ``true``, ``[120, 60]``, ``"x"``) or, when it is not one, as a string (``fusion=none``); the config's
    schema then validates it."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not re.fullmatch(r"[a-z_]+(\.[a-z_]+)+", key):
        raise argparse.ArgumentTypeError(f"expected SECTION.KEY=VALUE (e.g. optim.lr=1e-3); got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def flag_message(message: str, command: str | None, key: str | None = None) -> str:
    """A library message in the command's words: each config key the command has a flag for is followed by
    that flag (``train.batch_size (--batch-size)``), and the library parameter the error is about (``key``:
    ``sd``, ``device``...) or an sdprior parameter (``range_m``) becomes its flag."""
    flags: dict[str, str] = {}
    for flag, keys in CONFIG_FLAGS.get(command or "", {}).values():
        for name in keys:
            flags.setdefault(name, flag)
    if flags:
        names = sorted(flags, key=len, reverse=True)
        pattern = re.compile(r"(?<![\w.])(" + "|".join(map(re.escape, names)) + r")(?![\w.(])(?! \(-)")
        message = pattern.sub(lambda m: f"{m.group(1)} ({flags[m.group(1)]})", message)
    if key in PARAMETER_FLAGS and message.startswith(key):
        message = PARAMETER_FLAGS[key] + message[len(key) :]
    return _SDPRIOR_PARAMETER.sub(lambda m: PARAMETER_FLAGS[m.group(1)], message)


#: sdprior's parameter names in its messages (distinctive words: replaced wherever they stand)
_SDPRIOR_PARAMETER = re.compile(r"(?<![\w.])(range_m|resolution)\b")


# -- argument types ------------------------------------------------------------------------------------


def integer(minimum: int) -> Any:
    """An argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer; got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}; got {value}")
        return value

    return parse


def number(minimum: float = 0.0, strict: bool = False) -> Any:
    """An argparse type: a finite number >= ``minimum`` (> with ``strict``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"must be a number {'>' if strict else '>='} {minimum:g}; got {text!r}")
        return value

    return parse


def number_in(low: float, high: float) -> Any:
    """An argparse type: a finite number in [low, high]."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"must be a number in [{low:g}, {high:g}]; got {text!r}")
        return value

    return parse


def finite(text: str) -> float:
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number; got {text!r}")
    return value


def pair(text: str) -> tuple[float, float]:
    """An argparse type: ``DX,DY`` metres."""
    parts = text.replace(" ", "").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected DX,DY metres (e.g. 2,0); got {text!r}")
    return finite(parts[0]), finite(parts[1])


def extent(text: str) -> tuple[float, float]:
    """An argparse type: ``XxY`` metres."""
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected XxY metres (e.g. 120x60); got {text!r}")
    values = tuple(number(0.0, strict=True)(p) for p in parts)
    return values[0], values[1]
