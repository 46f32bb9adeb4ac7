"""Evaluation of a trained run: ``pmapnet eval`` (:func:`evaluate_run`) and the pieces ``predict`` shares.

The model's (B, 4, H, W) segmentation logits become the saved prediction form
(:func:`pmapnet.train.predictions`: soft-max probabilities, float16) and are scored by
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
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from sdprior.grid import EgoGrid

from .config import RunConfig, read_toml
from .data import MapDataset, SDInput, open_cache
from .errors import DataError, RunError
from .train import CHECKPOINT, CONFIG, EVAL_EPOCH, ShardSampler, predictions, read_checkpoint

#: ``--sd`` choices of ``pmapnet eval``
EVAL_SD_MODES = ("cached", "none", "shifted")


@dataclass
class LoadedRun:
    """A trained run, ready to predict: its configuration, the model (eval mode, on ``device``), its grid."""

    run_dir: Path
    config: RunConfig
    model: torch.nn.Module
    grid: EgoGrid
    device: torch.device
    step: int


def pick_device(name: str = "auto") -> torch.device:
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda: no CUDA device is available (use --device cpu)")
    if name not in ("cpu", "cuda"):
        raise DataError(f"unknown device {name!r}; use cpu, cuda or auto")
    return torch.device(name)


def load_run(run_dir: str | Path, device: str | torch.device = "auto") -> LoadedRun:
    """The model of a run directory's latest checkpoint (:class:`~pmapnet.errors.RunError` if unusable)."""
    from .models import build_model

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory not found: {run_dir}")
    if not (run_dir / CHECKPOINT).is_file() or not (run_dir / CONFIG).is_file():
        raise RunError(f"{run_dir} is not a pmapnet run (no {CHECKPOINT} / {CONFIG}); train one with 'pmapnet train'")
    cfg = RunConfig.from_dict(read_toml(run_dir / CONFIG), str(run_dir / CONFIG))
    payload = read_checkpoint(run_dir / CHECKPOINT)
    if payload.get("grid") is None:
        raise RunError(f"{run_dir / CHECKPOINT} records no grid")
    grid = EgoGrid.from_dict(payload["grid"])
    dev = device if isinstance(device, torch.device) else pick_device(device)
    model = build_model(cfg.model, grid)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise RunError(
            f"{run_dir / CHECKPOINT} does not fit its config.toml ({str(exc).splitlines()[0][:160]})"
        ) from None
    model.to(dev).eval()
    model.set_epoch(EVAL_EPOCH)
    return LoadedRun(run_dir, cfg, model, grid, dev, int(payload.get("step", 0)))


def eval_dataset(
    run: LoadedRun,
    cache: str | Path,
    sd: str = "cached",
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    bev_dir: str | Path | None = None,
    require_gt: bool = True,
) -> MapDataset:
    """The dataset ``run`` is evaluated on: ``cache`` checked against the run (grid, SD channels)."""
    if sd not in EVAL_SD_MODES:
        raise DataError(f"unknown --sd mode {sd!r}; use one of {', '.join(EVAL_SD_MODES)}")
    why = "the metrics need it"
    if run.config.model.bev_source == "observed":
        require_gt, why = True, "the observed BEV source simulates perception from it"
    data = open_cache(cache, "evaluation", require_gt=require_gt, why=why)
    if data.grid != run.grid:
        g = data.grid
        raise DataError(
            f"cache {cache} is {g.range_x:g}x{g.range_y:g} m @ {g.resolution:g} m; run {run.run_dir} was trained on "
            f"{run.grid.range_x:g}x{run.grid.range_y:g} m @ {run.grid.resolution:g} m"
        )
    channels = int(data.array_info("sd").shape[0])
    if channels != run.config.model.sd_channels:
        raise DataError(
            f"cache {cache} has {channels} SD channels; run {run.run_dir} was trained with {run.config.model.sd_channels}"
        )
    mode = {"cached": SDInput(), "none": SDInput("none"), "shifted": SDInput("shift", shift=shift)}[sd]
    cached_bev = run.config.model.bev_source == "cached"
    return MapDataset(
        data,
        mode,
        bev_dir=(bev_dir or "default") if cached_bev else None,
        bev_channels=run.config.model.bev_channels,
        require_gt=require_gt,
        role="evaluation",
    )


def iter_predictions(
    run: LoadedRun, dataset: MapDataset, batch_size: int = 4, workers: int = 0
) -> Iterator[tuple[np.ndarray, dict[str, torch.Tensor], dict[str, torch.Tensor]]]:
    """(predictions (B, 4, H, W) float16, the batch on the CPU, the model outputs on the CPU) in the
    cache's index order."""
    extra: dict[str, Any] = {"multiprocessing_context": "spawn"} if workers else {}
    loader = DataLoader(
        dataset,
        batch_sampler=ShardSampler(len(dataset), batch_size),
        num_workers=workers,
        generator=torch.Generator().manual_seed(0),
        **extra,
    )
    amp = run.config.train.amp and run.device.type == "cuda"
    with torch.no_grad():
        for batch in loader:
            on_device = {k: v.to(run.device) for k, v in batch.items()}
            with torch.autocast("cuda", dtype=torch.bfloat16) if amp else nullcontext():
                outputs = run.model(on_device)
            yield predictions(outputs["seg"]), batch, {k: v.float().cpu() for k, v in outputs.items()}


def measure_fps(run: LoadedRun, dataset: MapDataset, runs: int = 20, warmup: int = 3) -> float | None:
    """Forward passes per second at batch 1 (see the module docstring); ``None`` when ``runs`` is 0."""
    if runs <= 0:
        return None
    sample = {k: v.unsqueeze(0).to(run.device) for k, v in dataset[0].items()}
    amp = run.config.train.amp and run.device.type == "cuda"
    cuda = run.device.type == "cuda"
    times = []
    with torch.no_grad():
        for k in range(warmup + runs):
            if cuda:
                torch.cuda.synchronize(run.device)
            start = time.perf_counter()
            with torch.autocast("cuda", dtype=torch.bfloat16) if amp else nullcontext():
                run.model(sample)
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
) -> dict[str, Any]:
    """``pmapnet eval``: the ``sdprior eval-rasters --json`` object of the run's predictions on ``cache``
    plus ``fps`` (None when ``fps_runs`` is 0) and ``sd_mode`` (and ``sd_shift`` for ``shifted``)."""
    from sdprior.metrics import Evaluator

    run = load_run(run_dir, device)
    dataset = eval_dataset(run, cache, sd, shift, bev_dir)
    evaluator = Evaluator(run.grid, ap=ap)
    for pred, batch, _ in iter_predictions(run, dataset, batch_size, workers):
        evaluator.update(pred, batch["gt"].to(torch.uint8).numpy())
    result = evaluator.result()
    result["fps"] = measure_fps(run, dataset, fps_runs)
    result["sd_mode"] = sd
    if sd == "shifted":
        result["sd_shift"] = {"dx_m": shift[0], "dy_m": shift[1], "dyaw_deg": shift[2]}
    return result


def format_result(result: dict[str, Any]) -> str:
    """Readable tables (percent) of an :func:`evaluate_run` result."""
    from sdprior.classes import CLASSES

    def pct(value: float | None) -> str:
        return "-" if value is None else f"{100 * value:.2f}"

    cfg = result["config"]
    lines = [
        f"samples: {result['samples']}   canvas: {cfg['range_m'][0]:g} x {cfg['range_m'][1]:g} m at "
        f"{cfg['resolution_m']:g} m/px   SD input: {result.get('sd_mode', 'cached')}",
        "",
        f"{'IoU (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean")),
        f"{'all':16}" + "".join(f"{pct(result['iou'][c]):>14}" for c in CLASSES) + f"{pct(result['miou']):>14}",
    ]
    for label, values in result["iou_by_band"].items():
        lines.append(f"{label + ' m':16}" + "".join(f"{pct(values[c]):>14}" for c in (*CLASSES, "mean")))
    if result.get("ap") is not None:
        lines += ["", f"{'AP (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean"))]
        for t in cfg["thresholds_m"]:
            key = f"{t:g}"
            row = [result["ap"][c][key] for c in CLASSES]
            finite = [v for v in row if v is not None]
            mean = sum(finite) / len(finite) if finite else None
            lines.append(f"{'CD < ' + key + ' m':16}" + "".join(f"{pct(v):>14}" for v in (*row, mean)))
        lines.append(f"mAP: {pct(result['map'])}")
    fps = result.get("fps")
    lines.append("")
    lines.append(f"forward: {fps:.2f} FPS (batch 1, median)" if fps else "forward: not timed")
    return "\n".join(lines)
