"""The ``pmapnet`` command: ``pmapnet train | pretrain-mae | eval | predict | bench``.

User errors (:class:`pmapnet.errors.PMapNetError`, :class:`sdprior.errors.SdpriorError`, bad flags)
end with one line ``pmapnet: error: ...`` on stderr and exit status 2, never a traceback; an interrupt
exits with 130. Under ``torchrun`` only rank 0 prints. ``python -m pmapnet`` runs the same command.

This module imports no torch at import time (the model package does): without PyTorch installed
every command ends with one line naming the extra to install (:func:`main`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import warnings
from collections.abc import Sequence
from typing import Any, NoReturn

from sdprior.errors import ConfigError as SdpriorConfigError
from sdprior.errors import SdpriorError, first_line

from . import __version__
from .errors import PMapNetError

#: how to install what the commands need (PyTorch)
TORCH_HINT = "pip install 'sdprior[model]'"

#: sdprior parameter names -> pmapnet flags (sdprior's ConfigError messages name parameters)
PARAMETER_FLAGS = {"range_m": "--range", "resolution": "--res"}
_PARAMETER = re.compile(r"\b(" + "|".join(PARAMETER_FLAGS) + r")\b")


class UsageError(PMapNetError):
    """A bad command line (argparse's message)."""


class _Parser(argparse.ArgumentParser):
    """argparse, but errors raise :class:`UsageError` (printed as one line by :func:`main`)."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]  # "pmapnet train" -> "train"
        raise UsageError(f"{command}: {message}" if command else message)


# -- argument types ------------------------------------------------------------------------------------


def _int(minimum: int) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer; got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}; got {value}")
        return value

    return parse


def _float(minimum: float = 0.0, strict: bool = False) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"must be a number {'>' if strict else '>='} {minimum:g}; got {text!r}")
        return value

    return parse


def _float_in(low: float, high: float) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"must be a number in [{low:g}, {high:g}]; got {text!r}")
        return value

    return parse


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number; got {text!r}")
    return value


def _pair(text: str) -> tuple[float, float]:
    parts = text.replace(" ", "").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected DX,DY metres (e.g. 2,0); got {text!r}")
    return _finite(parts[0]), _finite(parts[1])


def _range(text: str) -> tuple[float, float]:
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected XxY metres (e.g. 120x60); got {text!r}")
    values = tuple(_float(0.0, strict=True)(p) for p in parts)
    return values[0], values[1]


# -- parser ------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from .config import REFINE_INPUTS  # imports torch (pmapnet.losses, pmapnet.models)
    from .models.config import BEV_SOURCES, FUSION_MODES, MASK_MODES, VARIANTS

    parser = _Parser(
        prog="pmapnet",
        description="P-MapNet's SD-prior model on sdprior caches: train, evaluate, predict, benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"pmapnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("train", help="train a model on a cache", description=_doc("train"))
    p.add_argument("--train-cache", required=True, metavar="DIR", help="sdprior cache with gt (training)")
    p.add_argument("--val-cache", required=True, metavar="DIR", help="sdprior cache with gt (validation each epoch)")
    p.add_argument("--config", metavar="FILE.toml", help="run configuration (configs/*.toml; flags override it)")
    p.add_argument("--out", metavar="RUN_DIR", help="run directory (default runs/<fusion>-<bev>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--fusion", choices=FUSION_MODES, help="SD fusion (model.fusion)")
    p.add_argument("--bev", choices=BEV_SOURCES, help="BEV source (model.bev_source)")
    p.add_argument("--variant", choices=VARIANTS, help="model variant (model.variant)")
    _budget_args(p, "train.seed, model.seed")
    p.add_argument("--sd-noise-xy", type=_float(), metavar="M", help="online SD misalignment std, metres")
    p.add_argument("--sd-noise-yaw", type=_float(), metavar="DEG", help="online SD misalignment std, degrees")
    p.add_argument(
        "--sd-dropout", type=_float(), metavar="P", help="fraction of samples without SD input (model.sd_dropout)"
    )
    p.add_argument("--train-bev", metavar="DIR", help="cached BEV features of --train-cache (default <cache>/bev)")
    p.add_argument("--val-bev", metavar="DIR", help="cached BEV features of --val-cache (default <cache>/bev)")
    hd = p.add_argument_group("HD-prior refinement (S+H)")
    hd.add_argument(
        "--refine",
        metavar="MAE_RUN",
        help="refine with the MAE of this 'pmapnet pretrain-mae' run (directory or checkpoint.pt): refine.mae_run",
    )
    hd.add_argument("--freeze-sd", action="store_true", default=None, help="train the MAE head only (refine.freeze_sd)")
    hd.add_argument("--init-sd", metavar="SD_RUN", help="initialise the SD model from this SD run (refine.init_sd)")
    hd.add_argument(
        "--refine-input",
        choices=REFINE_INPUTS,
        help="what the MAE sees: logits (reference code, default) or probabilities",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, no epoch lines")
    p.set_defaults(func=_train)

    p = sub.add_parser(
        "pretrain-mae", help="pre-train the HD prior's masked autoencoder on GT", description=_doc("pretrain-mae")
    )
    p.add_argument("--train-cache", required=True, metavar="DIR", help="sdprior cache with gt (training)")
    p.add_argument("--val-cache", required=True, metavar="DIR", help="sdprior cache with gt (validation each epoch)")
    p.add_argument("--config", metavar="FILE.toml", help="run configuration: [mae], [loss], [optim], [train] tables")
    p.add_argument("--out", metavar="RUN_DIR", help="run directory (default runs/mae-<mask>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--mask", choices=MASK_MODES, help="masking of the GT map (mae.mask.mode; default random)")
    p.add_argument(
        "--ratio",
        type=_float_in(0.0, 1.0),
        metavar="R",
        help="random mask: fixed masked fraction in [0, 1] (mae.mask.ratio; default drawn per sample)",
    )
    p.add_argument("--variant", choices=VARIANTS, help="MAE variant (mae.variant)")
    _budget_args(p, "train.seed, mae.mask.seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no epoch lines")
    p.set_defaults(func=_pretrain_mae)

    p = sub.add_parser("eval", help="evaluate a run on a cache", description=_doc("eval"))
    _run_args(p)
    p.add_argument("--json", action="store_true", help="print the sdprior eval-rasters JSON object plus fps")
    p.add_argument("--sd", choices=("cached", "none", "shifted"), help="SD input (default cached)")
    p.add_argument("--shift-m", type=_pair, metavar="DX,DY", help="with --sd shifted: ego-frame shift, metres")
    p.add_argument("--shift-yaw", type=_finite, metavar="DEG", help="with --sd shifted: heading shift, degrees")
    p.add_argument("--fps-runs", type=_int(0), default=20, metavar="N", help="timed batch-1 forwards (0: none)")
    p.add_argument("--no-ap", action="store_true", help="skip the (slower) vectorised AP")
    p.add_argument(
        "--realism", action="store_true", help="add sdprior's realism measures (skeleton-length ratio, fragments)"
    )
    p.set_defaults(func=_eval)

    p = sub.add_parser("predict", help="write prediction rasters (and PNGs)", description=_doc("predict"))
    _run_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (pred.npy, predict.json, png/)")
    p.add_argument("--png", action="store_true", help="also write one PNG per sample")
    p.add_argument("--png-limit", type=_int(0), metavar="N", help="at most N PNGs")
    p.set_defaults(func=_predict)

    p = sub.add_parser("bench", help="time the post-BEV model (or the MAE head)", description=_doc("bench"))
    p.add_argument("--config", metavar="FILE.toml", help="take the [model] (--refine: [mae]) table of a run config")
    p.add_argument("--refine", action="store_true", help="time the HD prior's MAE head alone, input (B, 4, H, W)")
    p.add_argument("--fusion", choices=FUSION_MODES, help="SD fusion (default cross-attn)")
    p.add_argument("--variant", choices=VARIANTS, help="model variant (default reference)")
    p.add_argument("--range", dest="range_m", type=_range, default=(120.0, 60.0), metavar="XxY", help="default 120x60")
    p.add_argument("--res", type=_float(0.0, strict=True), default=0.3, metavar="M", help="m/px (default 0.3)")
    p.add_argument("--bev-channels", type=_int(1), metavar="C", help="BEV channels (default 192)")
    p.add_argument("--batch-size", type=_int(1), default=1, metavar="B", help="default 1")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="default cpu")
    p.add_argument("--threads", type=_int(1), metavar="N", help="torch CPU threads")
    p.add_argument("--repeats", type=_int(1), default=20, metavar="N", help="timed runs (median; default 20)")
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.set_defaults(func=_bench)
    return parser


def _budget_args(p: argparse.ArgumentParser, seeded: str) -> None:
    """The training-loop flags of ``train`` and ``pretrain-mae`` (``seeded``: what ``--seed`` sets)."""
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--epochs", type=_int(1), metavar="N", help="train N epochs (train.epochs)")
    budget.add_argument("--max-steps", type=_int(1), metavar="N", help="train N optimizer steps (train.max_steps)")
    p.add_argument("--batch-size", type=_int(1), metavar="B", help="global batch (train.batch_size)")
    p.add_argument("--seed", type=_int(0), metavar="S", help=f"seed of everything ({seeded})")
    p.add_argument("--workers", type=_int(0), metavar="N", help="DataLoader workers (train.workers)")
    p.add_argument("--threads", type=_int(1), metavar="N", help="torch CPU threads (train.threads)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="train.device (default auto)")
    p.add_argument("--checkpoint-every", type=_int(1), metavar="N", help="also checkpoint every N steps")


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, metavar="RUN_DIR", help="a run directory of 'pmapnet train'")
    p.add_argument("--cache", required=True, metavar="DIR", help="sdprior cache to predict")
    p.add_argument("--bev-dir", metavar="DIR", help="cached BEV features (cached source; default <cache>/bev)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default auto")
    p.add_argument("--batch-size", type=_int(1), default=4, metavar="B", help="samples per forward (default 4)")


def _doc(command: str) -> str:
    return {
        "train": "Train the SD-prior model on an sdprior cache with ground truth, validating every epoch. "
        "Configuration: defaults < --config < flags; saved as RUN_DIR/config.toml. Checkpoints are atomic; "
        "--resume continues exactly. Distributed: torchrun --nproc-per-node N -m pmapnet train ... "
        "(--batch-size is the global batch). --refine MAE_RUN: the SD model followed by the HD prior "
        "pre-trained by 'pmapnet pretrain-mae', trained end to end with the loss on the refined output (S+H; "
        "P-MapNet fine-tunes 10 epochs); the run holds both parts (S and S+H load from it alone).",
        "pretrain-mae": "Pre-train the HD prior (P-MapNet's masked autoencoder) on the ground truth of an sdprior "
        "cache alone (no SD input): the GT map, masked (--mask), is reconstructed with the SD model's losses "
        "and optimiser. Validation: mIoU of the reconstruction and IoU on the masked area. Checkpoints, "
        "--resume, torchrun and the configuration as 'pmapnet train'; then 'pmapnet train --refine RUN_DIR'.",
        "eval": "IoU per class, mIoU, IoU by forward band, vectorised AP/mAP (sdprior's Evaluator, as "
        "'sdprior eval-rasters') and batch-1 FPS of a run on a cache; --sd none/shifted re-evaluate without "
        "the SD prior or with it misaligned. A refine run reports S (SD branch) and S+H (refined) from one "
        "pass; an MAE pre-training run the reconstruction of masked ground truth.",
        "predict": "Write OUT/pred.npy: (N, 4, H, W) float16 soft-max probabilities (background, divider, "
        "ped_crossing, boundary) in the cache's order, readable by 'sdprior eval-rasters'; --png adds pictures. "
        "A refine run: pred.npy is S+H, pred_S.npy S.",
        "bench": "Forward time (median), training-step time, peak memory and parameters of the post-BEV model; "
        "--refine: of the HD prior's MAE head alone (size: --config's [mae] table, default P-MapNet's).",
    }[command]


# -- commands ------------------------------------------------------------------------------------------


def _train(args: argparse.Namespace) -> int:
    from .train import train

    overrides: dict[str, Any] = {
        "model.fusion": args.fusion,
        "model.bev_source": args.bev,
        "model.variant": args.variant,
        "train.batch_size": args.batch_size,
        "train.seed": args.seed,
        "model.seed": args.seed,
        "train.workers": args.workers,
        "train.threads": args.threads,
        "train.device": args.device,
        "train.checkpoint_every": args.checkpoint_every,
        "data.sd_noise_xy_m": args.sd_noise_xy,
        "data.sd_noise_yaw_deg": args.sd_noise_yaw,
        "model.sd_dropout": args.sd_dropout,
    }
    overrides.update(_refine_overrides(args))
    _budget(args, overrides)
    out = _out_dir(args, overrides, "train")
    result = train(
        args.train_cache,
        args.val_cache,
        out,
        config=args.config,
        overrides=overrides,
        resume=args.resume,
        train_bev_dir=args.train_bev,
        val_bev_dir=args.val_bev,
        quiet=args.quiet,
    )
    _print_result(result)
    return 0


def _refine_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The [refine] keys of ``train``'s HD-prior flags (``--freeze-sd`` & co. need ``--refine``)."""
    given = [f for f, v in (("--freeze-sd", args.freeze_sd), ("--init-sd", args.init_sd)) if v]
    if args.refine_input is not None:
        given.append("--refine-input")
    if given and args.refine is None and not args.resume:
        raise UsageError(f"train: {given[0]} needs --refine MAE_RUN (it applies to HD-prior refinement only)")
    resolved = {
        name: (os.path.abspath(v) if v else None) for name, v in (("mae_run", args.refine), ("init_sd", args.init_sd))
    }
    return {
        "refine.mae_run": resolved["mae_run"],
        "refine.init_sd": resolved["init_sd"],
        "refine.freeze_sd": args.freeze_sd,
        "refine.input": args.refine_input,
    }


def _budget(args: argparse.Namespace, overrides: dict[str, Any]) -> None:
    if args.epochs is not None:
        overrides.update({"train.epochs": args.epochs, "train.max_steps": 0})
    if args.max_steps is not None:
        overrides.update({"train.max_steps": args.max_steps, "train.epochs": 0})


def _out_dir(args: argparse.Namespace, overrides: dict[str, Any], command: str) -> str:
    """``--out``, or the default run directory of the resolved configuration (not under torchrun)."""
    from .run_model import config_kind
    from .train import default_run_dir, resolve_config

    if args.resume and args.out is None:
        raise UsageError(f"{command}: --resume needs --out RUN_DIR (the run to continue)")
    if args.out is not None:
        return str(args.out)
    from . import distributed

    cfg = resolve_config(None, args.config, overrides, False)
    if distributed.env_world_size() > 1:
        raise UsageError(f"{command}: give --out RUN_DIR when running under torchrun (every rank must agree on it)")
    return str(default_run_dir(cfg, config_kind(cfg, command == "pretrain-mae")))


def _print_result(result: Any) -> None:
    if _is_main() and result.history:
        last = result.history[-1]
        miou = last.get("val_miou", float("nan"))
        extra = ""
        if "val_miou_S" in last:
            extra = f" (S+H; S {100 * last['val_miou_S']:.2f}%)"
        if "val_masked_miou" in last:
            extra = f" (reconstruction; masked area {100 * last['val_masked_miou']:.2f}%)"
        print(
            f"run {result.run_dir}: {result.step} steps, {result.epoch} complete epochs, "
            f"val mIoU {100 * miou:.2f}%{extra}, {result.samples_per_s:.1f} samples/s"
        )


def _pretrain_mae(args: argparse.Namespace) -> int:
    from .train import pretrain_mae

    overrides: dict[str, Any] = {
        "mae.mask.mode": args.mask,
        "mae.mask.ratio": args.ratio,
        "mae.variant": args.variant,
        "train.batch_size": args.batch_size,
        "train.seed": args.seed,
        "mae.mask.seed": args.seed,
        "train.workers": args.workers,
        "train.threads": args.threads,
        "train.device": args.device,
        "train.checkpoint_every": args.checkpoint_every,
    }
    if args.ratio is not None and args.mask in ("grid", "none"):
        raise UsageError(
            f"pretrain-mae: --ratio applies to --mask random only (--mask {args.mask} fixes what it masks)"
        )
    _budget(args, overrides)
    out = _out_dir(args, overrides, "pretrain-mae")
    result = pretrain_mae(
        args.train_cache, args.val_cache, out, config=args.config, overrides=overrides, resume=args.resume,
        quiet=args.quiet,
    )  # fmt: skip
    _print_result(result)
    return 0


def _shift(args: argparse.Namespace) -> tuple[str, tuple[float, float, float]]:
    shifted = args.shift_m is not None or args.shift_yaw is not None
    sd = args.sd or ("shifted" if shifted else "cached")
    if sd != "shifted" and shifted:
        raise UsageError(f"{args.command}: --shift-m / --shift-yaw need --sd shifted (not --sd {sd})")
    if sd == "shifted" and not shifted:
        raise UsageError(f"{args.command}: --sd shifted needs --shift-m DX,DY and/or --shift-yaw DEG")
    dx, dy = args.shift_m or (0.0, 0.0)
    return sd, (dx, dy, args.shift_yaw or 0.0)


def _eval(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_run, format_result

    sd, shift = _shift(args)
    result = evaluate_run(
        args.run,
        args.cache,
        sd=sd,
        shift=shift,
        device=args.device,
        batch_size=args.batch_size,
        bev_dir=args.bev_dir,
        fps_runs=args.fps_runs,
        ap=not args.no_ap,
        realism=args.realism,
    )
    print(json.dumps(result, indent=2) if args.json else format_result(result))
    return 0


def _predict(args: argparse.Namespace) -> int:
    from .predict import predict_run

    info = predict_run(
        args.run,
        args.cache,
        args.out,
        png=args.png,
        png_limit=args.png_limit,
        device=args.device,
        batch_size=args.batch_size,
        bev_dir=args.bev_dir,
    )
    shape = "x".join(str(v) for v in info["pred"]["shape"])
    pictures = f", {info['png']} PNGs in {os.path.join(args.out, 'png')}" if args.png else ""
    refined = f" (S+H; S in {os.path.join(args.out, 'pred_S.npy')})" if "pred_S" in info else ""
    print(f"{os.path.join(args.out, 'pred.npy')}: ({shape}) float16 probabilities{refined}{pictures}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from sdprior.grid import EgoGrid

    from .bench import bench
    from .config import RunConfig, load_config
    from .evaluate import pick_device

    pick_device(args.device)  # refuses cuda without a CUDA device

    cfg = load_config(args.config) if args.config else RunConfig()
    if args.refine:
        return _bench_mae(args, cfg, EgoGrid.make(args.range_m, args.res))
    changes = {"fusion": args.fusion, "variant": args.variant, "bev_channels": args.bev_channels}
    model_cfg = cfg.override({f"model.{k}": v for k, v in changes.items()}).model
    grid = EgoGrid.make(args.range_m, args.res)
    result = bench(
        model_cfg, grid, batch_size=args.batch_size, device=args.device, threads=args.threads, repeats=args.repeats
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"{result.get('fusion')} / {result.get('variant')}, C = {result.get('bev_channels')}, "
            f"{grid.range_x:g}x{grid.range_y:g} m @ {grid.resolution:g} m, batch {args.batch_size}, {args.device}: "
            f"forward {result['ms_per_forward']:.1f} ms, train step {result['train_step_ms']:.1f} ms, "
            f"peak {result['peak_mem_mb']:.0f} MB, {result['params']:,} parameters"
        )
    return 0


def _bench_mae(args: argparse.Namespace, cfg: Any, grid: Any) -> int:
    """``pmapnet bench --refine``: the MAE head alone (size: the config's [mae] table; default MAEConfig())."""
    from .bench import bench_mae

    for flag, value in (("--fusion", args.fusion), ("--bev-channels", args.bev_channels)):
        if value is not None:
            raise UsageError(f"bench: {flag} does not apply to --refine (the MAE head reads the 4-channel map only)")
    mae_cfg = cfg.override({"mae.variant": args.variant}).mae
    result = bench_mae(
        mae_cfg, grid, batch_size=args.batch_size, device=args.device, threads=args.threads, repeats=args.repeats
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"MAE head ({result['variant']}, patch {result['patch']}, embed {result['embed_dim']}, depth "
            f"{result['depth']}, {result['tokens']} tokens), {grid.range_x:g}x{grid.range_y:g} m @ "
            f"{grid.resolution:g} m, batch {args.batch_size}, {args.device}: forward {result['ms_per_forward']:.1f} ms, "
            f"train step {result['train_step_ms']:.1f} ms, peak {result['peak_mem_mb']:.0f} MB, "
            f"{result['params']:,} parameters"
        )
    return 0


# -- main -------------------------------------------------------------------------------------------------


def _is_main() -> bool:
    return os.environ.get("RANK", "0") == "0"


def _error(message: str) -> int:
    if _is_main():
        print(f"pmapnet: error: {message}", file=sys.stderr)
    return 2


def _flag_message(message: str) -> str:
    """An sdprior message with its parameter names replaced by this command's flags."""
    return _PARAMETER.sub(lambda m: PARAMETER_FLAGS[m.group(1)], message)


def _show_warning(message: Any, category: Any, filename: Any, lineno: Any, file: Any = None, line: Any = None) -> None:
    if _is_main():
        print(f"pmapnet: warning: {first_line(message)}", file=file or sys.stderr)


def _require_torch() -> None:
    """Every command runs PyTorch: without it (or with a broken install) one line says what to install.
    (The CLI path's first torch import is ``build_parser``'s of :mod:`pmapnet.models`.)"""
    try:
        import torch  # noqa: F401
    except (ImportError, OSError) as exc:
        raise PMapNetError(f"PyTorch cannot be imported ({first_line(exc)}); pmapnet needs it ({TORCH_HINT})") from None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``pmapnet`` command; returns the exit status."""
    warnings.showwarning = _show_warning
    try:
        _require_torch()
        parser = build_parser()
        args = parser.parse_args(None if argv is None else [str(a) for a in argv])
        if getattr(args, "func", None) is None:
            parser.print_help(sys.stderr)
            return 2
        return int(args.func(args) or 0)
    except PMapNetError as exc:
        return _error(first_line(exc))
    except SdpriorConfigError as exc:
        return _error(_flag_message(first_line(exc)))
    except SdpriorError as exc:
        return _error(first_line(exc))
    except KeyboardInterrupt:
        if _is_main():
            print("pmapnet: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except MemoryError:
        return _error("not enough memory for this job; lower --batch-size (or use a smaller model)")
    except (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as exc:
        return _error(f"{exc.strerror or exc}: {exc.filename}")
    except RuntimeError as exc:
        if "out of memory" in str(exc).lower():
            return _error("out of memory on the device; lower --batch-size (or use a smaller model)")
        raise


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
