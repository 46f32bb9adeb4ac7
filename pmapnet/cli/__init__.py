"""The ``pmapnet`` command: ``pmapnet train | pretrain-mae | eval | predict | bench``.

User errors (:class:`pmapnet.errors.PMapNetError`, :class:`sdprior.errors.SdpriorError`, bad flags)
end with one line ``pmapnet: error: ...`` on stderr and exit status 2, never a traceback; an interrupt
exits with 130. Under ``torchrun`` only rank 0 prints. ``python -m pmapnet`` runs the same command.

Parsing imports no torch (``pmapnet --help`` and ``--version`` work without it); a command that needs
PyTorch and cannot import it ends with one line naming the extra to install. Flags that set config keys
are one table (:data:`.args.CONFIG_FLAGS`); library messages name config keys, which are shown as the
flags the user typed (:func:`.args.flag_message`). Results are formatted by :mod:`pmapnet.report`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from collections.abc import Sequence
from typing import Any, NoReturn

from sdprior.errors import ConfigError as SdpriorConfigError
from sdprior.errors import SdpriorError, first_line

from .. import registry
from .._version import __version__
from ..config import MASK_MODES, REFINE_INPUTS, VARIANTS
from ..config.model import SD_INPUTS
from ..errors import ConfigError, Interrupted, PMapNetError
from . import args as a

#: how to install what the commands need (PyTorch)
TORCH_HINT = "pip install 'sdprior[model]'"


class UsageError(PMapNetError):
    """A bad command line (argparse's message)."""


class _Parser(argparse.ArgumentParser):
    """argparse, but errors raise :class:`UsageError` (printed as one line by :func:`main`)."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.partition(" ")[2]  # "pmapnet train" -> "train"
        raise UsageError(f"{command}: {message}" if command else message)


# -- parser ------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``pmapnet`` argument parser (torch-free)."""
    parser = _Parser(
        prog="pmapnet",
        description="P-MapNet's SD-prior model on sdprior caches: train, evaluate, predict, benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"pmapnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    fusions = registry.describe_choices(registry.FUSIONS)
    sources = registry.describe_choices(registry.BEV_SOURCES)

    p = sub.add_parser("train", help="train a model on a cache", description=_DOC["train"])
    _caches(p)
    p.add_argument("--config", metavar="FILE.toml", help="run configuration (configs/*.toml; flags override it)")
    p.add_argument("--out", metavar="RUN_DIR", help="run directory (default runs/<fusion>-<bev>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--fusion", metavar="NAME", help=f"SD fusion (model.fusion): {fusions}")
    p.add_argument(
        "--bev", metavar="NAME", help=f"BEV source (model.bev_source): {sources}; several joined by + (lidar+observed)"
    )
    p.add_argument("--variant", choices=VARIANTS, help="model variant (model.variant)")
    _loop(p, "train.seed, model.seed")
    p.add_argument("--sd-noise-xy", type=a.number(), metavar="M", help="online SD misalignment std, metres")
    p.add_argument("--sd-noise-yaw", type=a.number(), metavar="DEG", help="online SD misalignment std, degrees")
    p.add_argument(
        "--sd-dropout", type=a.number(), metavar="P", help="fraction of samples without SD input (model.sd_dropout)"
    )
    p.add_argument(
        "--sd-input",
        choices=SD_INPUTS,
        help="SD map as raster, polyline tokens (cache built with --sd-vectors) or both (model.sd_input)",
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
        "pretrain-mae", help="pre-train the HD prior's masked autoencoder on GT", description=_DOC["pretrain-mae"]
    )
    _caches(p)
    p.add_argument("--config", metavar="FILE.toml", help="run configuration: [mae], [loss], [optim], [train] tables")
    p.add_argument("--out", metavar="RUN_DIR", help="run directory (default runs/mae-<mask>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--mask", choices=MASK_MODES, help="masking of the GT map (mae.mask.mode; default random)")
    p.add_argument(
        "--ratio",
        type=a.number_in(0.0, 1.0),
        metavar="R",
        help="random mask: fixed masked fraction in [0, 1] (mae.mask.ratio; default drawn per sample)",
    )
    p.add_argument("--variant", choices=VARIANTS, help="MAE variant (mae.variant)")
    _loop(p, "train.seed, mae.mask.seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no epoch lines")
    p.set_defaults(func=_pretrain_mae)

    p = sub.add_parser("eval", help="evaluate a run on a cache", description=_DOC["eval"])
    _run_args(p)
    p.add_argument("--json", action="store_true", help="print the sdprior eval-rasters JSON object plus fps")
    p.add_argument("--sd", choices=("cached", "none", "shifted"), help="SD input (default cached)")
    p.add_argument("--shift-m", type=a.pair, metavar="DX,DY", help="with --sd shifted: ego-frame shift, metres")
    p.add_argument("--shift-yaw", type=a.finite, metavar="DEG", help="with --sd shifted: heading shift, degrees")
    p.add_argument("--fps-runs", type=a.integer(0), default=20, metavar="N", help="timed batch-1 forwards (0: none)")
    p.add_argument("--no-ap", action="store_true", help="skip the (slower) vectorised AP")
    p.add_argument(
        "--realism", action="store_true", help="add sdprior's realism measures (skeleton-length ratio, fragments)"
    )
    _vector_args(p, "also post-process the heads into vectors and score them against the cache's GT vectors")
    p.add_argument(
        "--protocol",
        choices=("maptr", "pmapnet", "pmapnet-fixed"),
        default="maptr",
        help="with --vectors: the vector AP protocol (default maptr)",
    )
    p.add_argument(
        "--vectors-out",
        metavar="FILE.parquet",
        help="with --vectors: also write the scored vectors there (GeoParquet, as predict --vectors), to score "
        "them again with 'sdprior eval-vectors' under another protocol without running the model",
    )
    p.set_defaults(func=_eval)

    p = sub.add_parser("predict", help="write prediction rasters (and PNGs)", description=_DOC["predict"])
    _run_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (pred.npy, predict.json, png/)")
    p.add_argument("--png", action="store_true", help="also write one PNG per sample")
    p.add_argument("--png-limit", type=a.integer(0), metavar="N", help="at most N PNGs")
    _vector_args(p, "also write OUT/vectors.parquet: the map elements (GeoParquet, ego and city frame)")
    p.set_defaults(func=_predict)

    p = sub.add_parser("bench", help="time the post-BEV model (or the MAE head)", description=_DOC["bench"])
    p.add_argument("--config", metavar="FILE.toml", help="take the [model] (--refine: [mae]) table of a run config")
    p.add_argument("--refine", action="store_true", help="time the HD prior's MAE head alone, input (B, 4, H, W)")
    p.add_argument("--fusion", metavar="NAME", help=f"SD fusion (default cross-attn): {fusions}")
    p.add_argument("--variant", choices=VARIANTS, help="model variant (default reference)")
    p.add_argument(
        "--range", dest="range_m", type=a.extent, default=(120.0, 60.0), metavar="XxY", help="default 120x60"
    )
    p.add_argument("--res", type=a.number(0.0, strict=True), default=0.3, metavar="M", help="m/px (default 0.3)")
    p.add_argument("--bev-channels", type=a.integer(1), metavar="C", help="BEV channels (default 192)")
    p.add_argument(
        "--bev", metavar="NAME", help=f"also time this BEV source alone (bev_ms_per_forward, bev_params): {sources}"
    )
    p.add_argument(
        "--points", type=a.integer(1), default=81920, metavar="N", help="with --bev lidar: points per sample (81920)"
    )
    p.add_argument("--sd-input", choices=SD_INPUTS, help="SD map as raster, polyline tokens or both (default raster)")
    p.add_argument(
        "--tokens", type=a.integer(1), default=200, metavar="N", help="with --sd-input tokens/both: tokens (200)"
    )
    p.add_argument("--batch-size", type=a.integer(1), default=1, metavar="B", help="default 1")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="default cpu")
    p.add_argument("--threads", type=a.integer(1), metavar="N", help="torch CPU threads")
    p.add_argument("--repeats", type=a.integer(1), default=20, metavar="N", help="timed runs (median; default 20)")
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.set_defaults(func=_bench)

    p = sub.add_parser(
        "export",
        help="export a run's model for deployment (torch.export .pt2 or ONNX)",
        description="Export the model of an 'sd' or 'refine' run (an MAE pre-training run is refused) as a program "
        "with plain float32 tensor inputs and outputs: a torch.export program (FILE.pt2, torch.export.save) or, "
        "with the optional ONNX packages (pip install 'sdprior[export]'), an ONNX model (FILE.onnx). Inputs: the "
        "BEV features 'bev' (cached source), the class raster 'observation' that the observed source's conv stem "
        "lifts (its simulation from ground truth is not exported) or nothing (sd-only), then the SD raster 'sd'; "
        "outputs seg, embedding, direction (a refine run: S+H, then sd_seg, sd_embedding, sd_direction). "
        "FILE.json beside it records the signature. The command reloads the written program and compares it "
        "with the run's model on a seeded batch; beyond the tolerance nothing is written.",
    )
    p.add_argument("--run", required=True, metavar="RUN_DIR", help="a run directory of 'pmapnet train' (sd or refine)")
    p.add_argument("--out", required=True, metavar="FILE", help="the program: FILE.pt2 or FILE.onnx (and FILE.json)")
    p.add_argument("--format", choices=("torch-export", "onnx"), default="torch-export", help="default torch-export")
    p.add_argument("--batch-size", type=a.integer(1), default=1, metavar="B", help="fixed batch size (default 1)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="device of the program (default cpu)")
    p.set_defaults(func=_export)

    p = sub.add_parser(
        "import-checkpoint",
        help="make a run of an original P-MapNet checkpoint (jike5/P-MapNet)",
        description="Map the state dict of an original P-MapNet checkpoint (PMapNet_SD, PMapNet_HD or its MAE "
        "pre-training model, saved with or without nn.DataParallel) onto pmapnet's reference model and write "
        "it as a run directory, for 'pmapnet eval' / 'predict' or as the SD run of 'train --init-sd'. Parts "
        "pmapnet does not have (P-MapNet's camera encoder and LiDAR PointPillars) are reported, one line each; "
        "the run's BEV source is the configuration's model.bev_source, 'cached' when the file does not set it. "
        "--config gives the model's sizes ([model], [mae]) and its grid ([data] range_m and resolution).",
    )
    p.add_argument("checkpoint", metavar="P_MAPNET.pth", help="P-MapNet's torch.save(model.state_dict()) file")
    p.add_argument(
        "--config", required=True, metavar="FILE.toml", help="run configuration of the checkpoint's model and grid"
    )
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory to write (absent or empty)")
    p.add_argument(
        "--kind",
        choices=("sd", "refine", "mae-pretrain"),
        help="run kind (default: PMapNet_SD -> sd, PMapNet_HD -> refine, the MAE alone -> mae-pretrain)",
    )
    p.set_defaults(func=_import_checkpoint)
    return parser


def _caches(p: argparse.ArgumentParser) -> None:
    p.add_argument("--train-cache", required=True, metavar="DIR", help="sdprior cache with gt (training)")
    p.add_argument("--val-cache", required=True, metavar="DIR", help="sdprior cache with gt (validation each epoch)")


def _loop(p: argparse.ArgumentParser, seeded: str) -> None:
    """The training-loop flags of ``train`` and ``pretrain-mae`` (``seeded``: what ``--seed`` sets)."""
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--epochs", type=a.integer(1), metavar="N", help="train N epochs (train.epochs)")
    budget.add_argument("--max-steps", type=a.integer(1), metavar="N", help="train N optimizer steps (train.max_steps)")
    p.add_argument("--batch-size", type=a.integer(1), metavar="B", help="global batch (train.batch_size)")
    p.add_argument("--seed", type=a.integer(0), metavar="S", help=f"seed of everything ({seeded})")
    p.add_argument("--workers", type=a.integer(0), metavar="N", help="DataLoader workers (train.workers)")
    p.add_argument("--threads", type=a.integer(1), metavar="N", help="torch CPU threads (train.threads)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="train.device (default auto)")
    p.add_argument("--checkpoint-every", type=a.integer(1), metavar="N", help="also checkpoint every N steps")
    p.add_argument("--lr", type=a.number(0.0, strict=True), metavar="LR", help="learning rate (optim.lr)")
    p.add_argument(
        "--amp", action=argparse.BooleanOptionalAction, default=None, help="bfloat16 autocast on CUDA (train.amp)"
    )
    p.add_argument(
        "--set",
        action="append",
        type=a.assignment,
        metavar="SECTION.KEY=VALUE",
        help="set any config key, e.g. --set optim.weight_decay=1e-4 --set model.observed.occluders=0 (repeatable)",
    )
    p.add_argument(
        "--checkpoint-minutes",
        type=a.number(),
        metavar="M",
        help="also checkpoint every M minutes (train.checkpoint_minutes; default 10, 0: off)",
    )
    _no_verify(p)
    kept = p.add_argument_group("validation, kept checkpoints, early stopping, warm-up, TensorBoard")
    kept.add_argument(
        "--val-every-epochs",
        type=a.integer(0),
        metavar="N",
        help="validate at the end of every N-th epoch (default 1; 0: not by epochs)",
    )
    kept.add_argument(
        "--val-every-steps", type=a.integer(0), metavar="N", help="also validate every N steps, mid-epoch (0: off)"
    )
    kept.add_argument(
        "--best-metric",
        metavar="COLUMN",
        help="keep the best metrics.csv row by this column as RUN_DIR/best.pt (e.g. val_miou; train.best_metric)",
    )
    kept.add_argument(
        "--keep-last",
        type=a.integer(0),
        metavar="K",
        help="keep the checkpoints of the last K rows in RUN_DIR/checkpoints",
    )
    kept.add_argument(
        "--early-stop-patience",
        type=a.integer(0),
        metavar="N",
        help="stop after N validations without improving --best-metric (train.early_stop_patience; 0: off)",
    )
    kept.add_argument(
        "--warmup-steps",
        type=a.integer(0),
        metavar="N",
        help="linear learning-rate warm-up over N steps (optim.warmup_steps)",
    )
    kept.add_argument(
        "--tensorboard",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="TensorBoard event files in RUN_DIR/tb when tensorboard is installed (train.tensorboard; default on)",
    )


def _no_verify(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--no-verify",
        dest="verify",
        action="store_false",
        default=None,
        help="skip checking the caches' chunks against their manifests (data.verify)",
    )


def _vector_args(p: argparse.ArgumentParser, what: str) -> None:
    """``--vectors`` and the post-processing's ``--set vectorize.KEY=VALUE`` of eval and predict."""
    p.add_argument("--vectors", action="store_true", help=what)
    p.add_argument(
        "--set",
        action="append",
        type=a.assignment,
        metavar="vectorize.KEY=VALUE",
        help="with --vectors: a post-processing parameter, e.g. --set vectorize.dbscan_eps=1.0 (repeatable)",
    )


def _vectorize(args: argparse.Namespace) -> Any:
    """The ``[vectorize]`` table of ``--set`` (given without ``--vectors``: refused)."""
    from ..vectors import vectorize_config

    if args.set and not args.vectors:
        raise UsageError(f"{args.command}: --set vectorize.KEY=VALUE applies to --vectors; it is not given")
    return vectorize_config(args.set)


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, metavar="RUN_DIR", help="a run directory of 'pmapnet train'")
    p.add_argument(
        "--checkpoint",
        metavar="last|best|PATH",
        help="which checkpoint of the run: last (checkpoint.pt, default), best (best.pt) or a file, e.g. a kept "
        "checkpoints/epoch-003-step-0000120.pt",
    )
    p.add_argument("--cache", required=True, metavar="DIR", help="sdprior cache to predict")
    p.add_argument("--bev-dir", metavar="DIR", help="cached BEV features (cached source; default <cache>/bev)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default auto")
    p.add_argument("--batch-size", type=a.integer(1), default=4, metavar="B", help="samples per forward (default 4)")
    _no_verify(p)


_DOC = {
    "train": "Train the SD-prior model on an sdprior cache with ground truth, validating every epoch. "
    "Configuration: defaults < --config < flags; saved as RUN_DIR/config.toml. Checkpoints are atomic; "
    "the same command plus --resume continues exactly (a larger --epochs/--max-steps extends the run). "
    "Distributed: torchrun --nproc-per-node N -m pmapnet train ... "
    "(--batch-size is the global batch). --bev module:Class trains your own BEV encoder (a pmapnet.BEVSource). "
    "--refine MAE_RUN: the SD model followed by the HD prior pre-trained by 'pmapnet pretrain-mae', trained end "
    "to end with the loss on the refined output (S+H; P-MapNet fine-tunes 10 epochs); the run holds both parts "
    "(S and S+H load from it alone).",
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
    "--bev NAME: also the BEV source alone (bev_ms_per_forward, bev_params; --bev lidar on --points synthetic "
    "points per sample); --refine: of the HD prior's MAE head alone (size: --config's [mae] table, default P-MapNet's).",
}


# -- commands ------------------------------------------------------------------------------------------


def _train(args: argparse.Namespace) -> int:
    return _fit(args, "train", None)


def _pretrain_mae(args: argparse.Namespace) -> int:
    return _fit(args, "pretrain-mae", "mae-pretrain")


def _fit(args: argparse.Namespace, command: str, kind: str | None) -> int:
    from ..engine.fit import fit
    from ..report import best_summary, train_summary

    overrides = a.overrides(command, args)
    out = _out_dir(args, overrides, command, kind)
    result = fit(
        args.train_cache,
        args.val_cache,
        out,
        config=args.config,
        overrides=overrides,
        kind=kind,
        resume=args.resume,
        train_bev_dir=getattr(args, "train_bev", None),
        val_bev_dir=getattr(args, "val_bev", None),
        quiet=args.quiet,
    )
    if _is_main() and result.history:
        print(train_summary(result.run_dir, result.step, result.epoch, result.history, result.samples_per_s))
        kept = best_summary(result.best, result.stopped)
        if kept:
            print(kept)
    return 0


def _out_dir(args: argparse.Namespace, overrides: dict[str, Any], command: str, kind: str | None) -> str:
    """``--out``, or the default run directory of the resolved configuration (not under torchrun)."""
    from ..engine import distributed
    from ..runs.kinds import kind_of
    from ..runs.layout import default_run_dir, resolve_config

    if args.resume and args.out is None:
        raise UsageError(f"{command}: --resume needs --out RUN_DIR (the run to continue)")
    if args.out is not None:
        return str(args.out)
    if distributed.env_world_size() > 1:
        raise UsageError(f"{command}: give --out RUN_DIR when running under torchrun (every rank must agree on it)")
    cfg = resolve_config(args.config, overrides)
    return str(default_run_dir(kind_of(cfg, kind).default_name(cfg)))


def _shift(args: argparse.Namespace) -> tuple[str, tuple[float, float, float]]:
    """``--sd`` (default ``shifted`` when a shift is given, else ``cached``) and the shift."""
    shifted = args.shift_m is not None or args.shift_yaw is not None
    sd = args.sd or ("shifted" if shifted else "cached")
    dx, dy = args.shift_m or (0.0, 0.0)
    return sd, (dx, dy, args.shift_yaw or 0.0)


def _eval(args: argparse.Namespace) -> int:
    from ..evaluate import evaluate_run
    from ..report import format_result

    sd, shift = _shift(args)
    if args.vectors_out and not args.vectors:
        raise UsageError("eval: --vectors-out writes the vectors of --vectors; it is not given")
    if args.vectors_out and not os.path.isdir(os.path.dirname(os.path.abspath(args.vectors_out))):
        raise UsageError(f"eval: --vectors-out {args.vectors_out}: its directory does not exist")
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
        verify=args.verify is not False,
        checkpoint=args.checkpoint,
        vectors=args.vectors,
        protocol=args.protocol,
        vectorize=_vectorize(args),
        vectors_out=args.vectors_out,
    )
    print(json.dumps(result, indent=2) if args.json else format_result(result))
    return 0


def _predict(args: argparse.Namespace) -> int:
    from ..predict import predict_run

    info = predict_run(
        args.run,
        args.cache,
        args.out,
        png=args.png,
        png_limit=args.png_limit,
        device=args.device,
        batch_size=args.batch_size,
        bev_dir=args.bev_dir,
        verify=args.verify is not False,
        checkpoint=args.checkpoint,
        vectors=args.vectors,
        vectorize=_vectorize(args),
    )
    shape = "x".join(str(v) for v in info["pred"]["shape"])
    pictures = f", {info['png']} PNGs in {os.path.join(args.out, 'png')}" if args.png else ""
    refined = f" (S+H; S in {os.path.join(args.out, 'pred_S.npy')})" if "pred_S" in info else ""
    print(f"{os.path.join(args.out, 'pred.npy')}: ({shape}) float16 probabilities{refined}{pictures}")
    if "vectors" in info:
        v = info["vectors"]
        print(f"{os.path.join(args.out, v['file'])}: {v['elements']} map elements of {v['samples']} samples")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from sdprior.grid import EgoGrid

    from ..bench import bench, bench_mae
    from ..config import RunConfig, load_config
    from ..report import bench_summary

    cfg = load_config(args.config) if args.config else RunConfig()
    grid = EgoGrid.make(args.range_m, args.res)
    options = {"batch_size": args.batch_size, "device": args.device, "threads": args.threads, "repeats": args.repeats}
    if args.refine:
        for flag, value in (("--fusion", args.fusion), ("--bev-channels", args.bev_channels), ("--bev", args.bev),
                            ("--sd-input", args.sd_input)):  # fmt: skip
            if value is not None:
                raise UsageError(
                    f"bench: {flag} does not apply to --refine (the MAE head reads the 4-channel map only)"
                )
        result = bench_mae(cfg.override({"mae.variant": args.variant}).mae, grid, **options)
    else:
        changes = {"fusion": args.fusion, "variant": args.variant, "bev_channels": args.bev_channels,
                   "bev_source": args.bev, "sd_input": args.sd_input}  # fmt: skip
        model_cfg = cfg.override({f"model.{k}": v for k, v in changes.items()}).model
        result = bench(model_cfg, grid, **options, bev=args.bev is not None, points=args.points, tokens=args.tokens)
    print(json.dumps(result, indent=2) if args.json else bench_summary(result))
    return 0


def _import_checkpoint(args: argparse.Namespace) -> int:
    from ..convert import import_checkpoint

    try:
        result = import_checkpoint(args.checkpoint, args.out, config=args.config, kind=args.kind)
    except PMapNetError as exc:  # shown as it is: no flag of this command sets a config key
        return _error(first_line(exc))
    for line in result.lines():
        print(line)
    return 0


def _export(args: argparse.Namespace) -> int:
    from ..export import export_run
    from ..report import export_summary

    info = export_run(args.run, args.out, format=args.format, batch_size=args.batch_size, device=args.device)
    print(export_summary(args.out, info))
    return 0


# -- main -------------------------------------------------------------------------------------------------


def _is_main() -> bool:
    return os.environ.get("RANK", "0") == "0"


def _error(message: str) -> int:
    if _is_main():
        print(f"pmapnet: error: {message}", file=sys.stderr)
    return 2


def _show_warning(message: Any, category: Any, filename: Any, lineno: Any, file: Any = None, line: Any = None) -> None:
    if _is_main():
        print(f"pmapnet: warning: {first_line(message)}", file=file or sys.stderr)


def _require_torch() -> None:
    """Every command runs PyTorch: without it (or with a broken install) one line says what to install."""
    try:
        import torch  # noqa: F401
    except (ImportError, OSError) as exc:
        raise PMapNetError(f"PyTorch cannot be imported ({first_line(exc)}); pmapnet needs it ({TORCH_HINT})") from None


def _out_of_memory(exc: BaseException) -> str | None:
    """The one-line message of an out-of-memory error (CUDA's exception type; the CPU allocator's message)."""
    torch = sys.modules.get("torch")
    cuda_oom = getattr(getattr(torch, "cuda", None), "OutOfMemoryError", None)
    if cuda_oom is not None and isinstance(exc, cuda_oom):
        return "out of memory on the device; lower --batch-size (or use a smaller model)"
    if isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc):  # torch's DefaultCPUAllocator
        return "out of memory; lower --batch-size (or use a smaller model)"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``pmapnet`` command; returns the exit status."""
    warnings.showwarning = _show_warning
    args: argparse.Namespace | None = None
    try:
        parser = build_parser()
        args = parser.parse_args(None if argv is None else [str(v) for v in argv])
        if getattr(args, "func", None) is None:
            parser.print_help(sys.stderr)
            return 2
        _require_torch()
        return int(args.func(args) or 0)
    except Interrupted as exc:  # a checkpoint was written; the shell's codes for SIGINT and SIGTERM
        if _is_main():
            print(f"pmapnet: {first_line(exc)}", file=sys.stderr)
        return 143 if exc.signal_name == "SIGTERM" else 130
    except ConfigError as exc:
        return _error(a.flag_message(first_line(exc), getattr(args, "command", None), exc.key))
    except PMapNetError as exc:
        return _error(a.flag_message(first_line(exc), getattr(args, "command", None)))
    except SdpriorConfigError as exc:  # sdprior's messages name its parameters (range_m...)
        return _error(a.flag_message(first_line(exc), None))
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
        message = _out_of_memory(exc)
        if message is None:
            raise
        return _error(message)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
