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

Run kinds (``run.json`` ``"kind"``, :func:`pmapnet.run_model.run_kind`):

- ``sd``: the SD-prior model; the result is the object above.
- ``refine`` (S+H, :class:`~pmapnet.models.RefinedPMapNet`): ONE pass over the cache scores both
  outputs of the same forward: ``"S"``, the SD branch's initial prediction (``sd_seg``, what
  :meth:`RefinedPMapNet.forward_sd` returns), and ``"S+H"``, the prediction refined by the HD prior
  (``seg``). The result is ``{"S": {...}, "S+H": {...}}``, each the object of an SD-only run. Their
  ``fps`` time different forwards: ``S`` batch-1 ``forward_sd`` (BEV source + SD model), ``S+H`` the
  whole refined model (SD model + MAE head). ``--sd none|shifted`` change the SD branch's input, so
  both S and S+H.
- ``mae-pretrain`` (:class:`~pmapnet.models.MAEPretrainer`): the reconstruction of masked ground truth.
  Each sample's GT map is masked as in pre-training's validation (the run's ``[mae.mask]``, drawn at
  a fixed epoch, so every call masks alike) and the MAE's output is scored against the unmasked GT:
  the object above (``iou``, ``miou``, ``iou_by_band``, ``ap``, ``map``, ``fps`` of batch-1
  masking + MAE) plus ``kind``, ``mask`` (the mask configuration), ``masked_area`` (IoU per class
  and mean over the pixels that the mask zeroed in that class's channel only, and the masked
  fraction of each class channel) and ``input`` (``iou``, ``miou``, ``iou_by_band`` of the masked
  input itself scored as a prediction: the baseline that the reconstruction must beat). Such a run
  reads no SD input: ``--sd`` other than ``cached`` is refused.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator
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

#: run kinds (as :data:`pmapnet.run_model.RUN_KINDS`)
SD, PRETRAIN, REFINE = "sd", "mae-pretrain", "refine"

#: the two results of a refine run: result key -> the output key of its segmentation logits
REFINE_HEADS = {"S": "sd_seg", "S+H": "seg"}


@dataclass
class LoadedRun:
    """A trained run, ready to predict: its configuration, the model (eval mode, on ``device``), its grid,
    and its kind (``sd``, ``refine`` or ``mae-pretrain``)."""

    run_dir: Path
    config: RunConfig
    model: torch.nn.Module
    grid: EgoGrid
    device: torch.device
    step: int
    kind: str = SD


def pick_device(name: str = "auto") -> torch.device:
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda: no CUDA device is available (use --device cpu)")
    if name not in ("cpu", "cuda"):
        raise DataError(f"unknown device {name!r}; use cpu, cuda or auto")
    return torch.device(name)


def load_run(
    run_dir: str | Path,
    device: str | torch.device = "auto",
    kinds: tuple[str, ...] | None = None,
    command: str = "this command",
    hint: str = "",
) -> LoadedRun:
    """The model of a run directory's latest checkpoint, of any run kind (:class:`~pmapnet.errors.RunError`
    if unusable). ``kinds``: the run kinds the caller accepts (others are refused before the model is
    built, naming ``command``, with ``hint`` appended); None accepts all."""
    from .run_model import COMMANDS, build_run_model, run_kind

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory not found: {run_dir}")
    if not (run_dir / CHECKPOINT).is_file() or not (run_dir / CONFIG).is_file():
        raise RunError(f"{run_dir} is not a pmapnet run (no {CHECKPOINT} / {CONFIG}); train one with 'pmapnet train'")
    kind = run_kind(run_dir)
    if kinds is not None and kind not in kinds:
        takes = " or ".join(f"'{COMMANDS[k]}'" for k in kinds)
        raise RunError(f"{run_dir} is a {kind} run ('{COMMANDS[kind]}'); {command} takes a run of {takes}{hint}")
    cfg = RunConfig.from_dict(read_toml(run_dir / CONFIG), str(run_dir / CONFIG))
    payload = read_checkpoint(run_dir / CHECKPOINT)
    if payload.get("grid") is None:
        raise RunError(f"{run_dir / CHECKPOINT} records no grid")
    grid = EgoGrid.from_dict(payload["grid"])
    dev = device if isinstance(device, torch.device) else pick_device(device)
    model: Any = build_run_model(cfg, grid, kind)  # every run model has set_epoch (pmapnet.run_model)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:
        raise RunError(
            f"{run_dir / CHECKPOINT} does not fit its config.toml ({str(exc).splitlines()[0][:160]})"
        ) from None
    model.to(dev).eval()
    model.set_epoch(EVAL_EPOCH)
    return LoadedRun(run_dir, cfg, model, grid, dev, int(payload.get("step", 0)), kind)


def eval_dataset(
    run: LoadedRun,
    cache: str | Path,
    sd: str = "cached",
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    bev_dir: str | Path | None = None,
    require_gt: bool = True,
) -> MapDataset:
    """The dataset ``run`` is evaluated on: ``cache`` checked against the run (grid, SD channels; an MAE
    pre-training run only needs the grid and ``gt``)."""
    if sd not in EVAL_SD_MODES:
        raise DataError(f"unknown --sd mode {sd!r}; use one of {', '.join(EVAL_SD_MODES)}")
    pretrain = run.kind == PRETRAIN
    if pretrain and sd != "cached":
        raise DataError(f"--sd {sd}: run {run.run_dir} is an MAE pre-training run; it reads no SD input")
    why = "the metrics need it"
    if pretrain:
        require_gt, why = True, "the MAE pre-training run reconstructs it"
    elif run.config.model.bev_source == "observed":
        require_gt, why = True, "the observed BEV source simulates perception from it"
    data = open_cache(cache, "evaluation", require_gt=require_gt, why=why)
    if data.grid != run.grid:
        g = data.grid
        raise DataError(
            f"cache {cache} is {g.range_x:g}x{g.range_y:g} m @ {g.resolution:g} m; run {run.run_dir} was trained on "
            f"{run.grid.range_x:g}x{run.grid.range_y:g} m @ {run.grid.resolution:g} m"
        )
    if not pretrain:
        channels = int(data.array_info("sd").shape[0])
        if channels != run.config.model.sd_channels:
            raise DataError(
                f"cache {cache} has {channels} SD channels; run {run.run_dir} was trained with "
                f"{run.config.model.sd_channels}"
            )
    mode = {"cached": SDInput(), "none": SDInput("none"), "shifted": SDInput("shift", shift=shift)}[sd]
    cached_bev = not pretrain and run.config.model.bev_source == "cached"
    return MapDataset(
        data,
        mode,
        bev_dir=(bev_dir or "default") if cached_bev else None,
        bev_channels=run.config.model.bev_channels,
        require_gt=require_gt,
        role="evaluation",
    )


def _autocast(run: LoadedRun) -> Any:
    amp = run.config.train.amp and run.device.type == "cuda"
    return torch.autocast("cuda", dtype=torch.bfloat16) if amp else nullcontext()


def iter_outputs(
    run: LoadedRun, dataset: MapDataset, batch_size: int = 4, workers: int = 0
) -> Iterator[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]]:
    """(the batch on the CPU, the model outputs on the CPU as float32) in the cache's index order: one
    forward of the run's model per batch (a refine run's outputs hold both S, ``sd_seg``, and S+H, ``seg``)."""
    extra: dict[str, Any] = {"multiprocessing_context": "spawn"} if workers else {}
    loader = DataLoader(
        dataset,
        batch_sampler=ShardSampler(len(dataset), batch_size),
        num_workers=workers,
        generator=torch.Generator().manual_seed(0),
        **extra,
    )
    with torch.no_grad():
        for batch in loader:
            on_device = {k: v.to(run.device) for k, v in batch.items()}
            with _autocast(run):
                outputs = run.model(on_device)
            yield batch, {k: v.float().cpu() for k, v in outputs.items()}


def iter_predictions(
    run: LoadedRun, dataset: MapDataset, batch_size: int = 4, workers: int = 0
) -> Iterator[tuple[np.ndarray, dict[str, torch.Tensor], dict[str, torch.Tensor]]]:
    """(predictions (B, 4, H, W) float16 of the run's final output ``seg`` — S+H for a refine run —, the
    batch on the CPU, the model outputs on the CPU) in the cache's index order."""
    for batch, outputs in iter_outputs(run, dataset, batch_size, workers):
        yield predictions(outputs["seg"]), batch, outputs


def measure_fps(
    run: LoadedRun,
    dataset: MapDataset,
    runs: int = 20,
    warmup: int = 3,
    forward: Callable[[dict[str, torch.Tensor]], Any] | None = None,
) -> float | None:
    """Forward passes per second at batch 1 (see the module docstring); ``None`` when ``runs`` is 0.
    ``forward``: what is timed (default: the run's whole model, ``run.model(batch)``)."""
    if runs <= 0:
        return None
    fn = forward or run.model
    sample = {k: v.unsqueeze(0).to(run.device) for k, v in dataset[0].items()}
    cuda = run.device.type == "cuda"
    times = []
    with torch.no_grad():
        for k in range(warmup + runs):
            if cuda:
                torch.cuda.synchronize(run.device)
            start = time.perf_counter()
            with _autocast(run):
                fn(sample)
            if cuda:
                torch.cuda.synchronize(run.device)
            if k >= warmup:
                times.append(time.perf_counter() - start)
    return 1.0 / statistics.median(times)


def _evaluator(grid: EgoGrid, ap: bool, realism: bool) -> Any:
    from sdprior.metrics import Evaluator

    return Evaluator(grid, ap=ap, realism=realism)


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
    realism: bool = False,
) -> dict[str, Any]:
    """``pmapnet eval``: the ``sdprior eval-rasters --json`` object of the run's predictions on ``cache``
    plus ``fps`` (None when ``fps_runs`` is 0) and ``sd_mode`` (and ``sd_shift`` for ``shifted``).

    A refine run gives ``{"S": {...}, "S+H": {...}}`` (both from one pass); an MAE pre-training run the
    scores of its reconstruction of masked GT (see the module docstring). ``realism``: pass
    ``realism=True`` to sdprior's Evaluator (its result gains ``"realism"``)."""
    run = load_run(run_dir, device)
    dataset = eval_dataset(run, cache, sd, shift, bev_dir)
    if run.kind == PRETRAIN:
        return _evaluate_pretrain(run, dataset, batch_size, fps_runs, ap, workers, realism)
    heads = REFINE_HEADS if run.kind == REFINE else {"": "seg"}
    evaluators = {name: _evaluator(run.grid, ap, realism) for name in heads}
    for batch, outputs in iter_outputs(run, dataset, batch_size, workers):
        gt = batch["gt"].to(torch.uint8).numpy()
        for name, key in heads.items():
            evaluators[name].update(predictions(outputs[key]), gt)
    timed: dict[str, Callable[[dict[str, torch.Tensor]], Any]] = {"": run.model, "S+H": run.model}
    if run.kind == REFINE:
        timed["S"] = run.model.forward_sd  # type: ignore[assignment]
    results = {}
    for name, evaluator in evaluators.items():
        result = evaluator.result()
        result["fps"] = measure_fps(run, dataset, fps_runs, forward=timed[name])
        result["sd_mode"] = sd
        if sd == "shifted":
            result["sd_shift"] = {"dx_m": shift[0], "dy_m": shift[1], "dyaw_deg": shift[2]}
        results[name] = result
    return results if run.kind == REFINE else results[""]


def _evaluate_pretrain(
    run: LoadedRun, dataset: MapDataset, batch_size: int, fps_runs: int, ap: bool, workers: int, realism: bool
) -> dict[str, Any]:
    """Scores of an MAE pre-training run's reconstruction of masked GT (see the module docstring); the
    masked-area IoU is pre-training validation's (:class:`pmapnet.train.MaskedAreaIoU`)."""
    from sdprior.metrics import Evaluator

    from .train import MaskedAreaIoU

    evaluator = _evaluator(run.grid, ap, realism)
    baseline = Evaluator(run.grid, ap=False)
    area = MaskedAreaIoU()
    for batch, outputs in iter_outputs(run, dataset, batch_size, workers):
        gt = batch["gt"].to(torch.uint8).numpy()
        evaluator.update(predictions(outputs["seg"]), gt)
        baseline.update(outputs["input"].numpy(), gt)  # 4 channels: arg-max, background first
        area.update(outputs["seg"], batch["gt"], outputs["masked"] > 0.5)
    result = evaluator.result()
    result["fps"] = measure_fps(run, dataset, fps_runs)
    result["sd_mode"] = "cached"
    result["kind"] = PRETRAIN
    result["mask"] = _mask_dict(run)
    result["masked_area"] = area.result()
    scored = baseline.result()
    result["input"] = {k: scored[k] for k in ("iou", "miou", "iou_by_band")}
    return result


def _mask_dict(run: LoadedRun) -> dict[str, Any] | None:
    """The masking the pre-training run's model applies (its ``[mae.mask]``)."""
    mask = getattr(run.model, "mask_cfg", None) or getattr(getattr(run.config, "mae", None), "mask", None)
    return None if mask is None else _plain(mask.to_dict())


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def format_result(result: dict[str, Any]) -> str:
    """Readable tables (percent) of an :func:`evaluate_run` result (a refine run's S and S+H side by side)."""
    from sdprior.classes import CLASSES

    if "S" in result and "S+H" in result:
        return _format_pair(result["S"], result["S+H"])
    cfg = result["config"]
    lines = [
        _header(result),
        "",
        f"{'IoU (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean")),
        f"{'all':16}" + "".join(f"{_pct(result['iou'][c]):>14}" for c in CLASSES) + f"{_pct(result['miou']):>14}",
    ]
    for label, values in result["iou_by_band"].items():
        lines.append(f"{label + ' m':16}" + "".join(f"{_pct(values[c]):>14}" for c in (*CLASSES, "mean")))
    if result.get("kind") == PRETRAIN:
        area, base = result["masked_area"], result["input"]
        lines.append(
            f"{'masked area':16}"
            + "".join(f"{_pct(area['iou'][c]):>14}" for c in CLASSES)
            + f"{_pct(area['miou']):>14}"
        )
        lines.append(
            f"{'masked input':16}"
            + "".join(f"{_pct(base['iou'][c]):>14}" for c in CLASSES)
            + f"{_pct(base['miou']):>14}"
        )
        lines.append(f"{'masked (% px)':16}" + "".join(f"{_pct(area['fraction'][c]):>14}" for c in CLASSES))
    if result.get("ap") is not None:
        lines += ["", f"{'AP (%)':16}" + "".join(f"{c:>14}" for c in (*CLASSES, "mean"))]
        for t in cfg["thresholds_m"]:
            key = f"{t:g}"
            row = [result["ap"][c][key] for c in CLASSES]
            lines.append(f"{'CD < ' + key + ' m':16}" + "".join(f"{_pct(v):>14}" for v in (*row, _mean(row))))
        lines.append(f"mAP: {_pct(result['map'])}")
    if result.get("realism") is not None:
        lines += ["", *_realism_lines([result["realism"]], 14)]
    fps = result.get("fps")
    lines.append("")
    lines.append(f"forward: {fps:.2f} FPS (batch 1, median)" if fps else "forward: not timed")
    return "\n".join(lines)


def _realism_lines(realisms: list[dict[str, Any]], width: int, which: str = "") -> list[str]:
    """sdprior's realism measures (skeleton-length ratio pred/GT; fragments per 100 m of GT, predicted and
    the GT's own) of one result, or of several side by side (``a / b`` cells), overall and per band."""
    from sdprior.classes import CLASSES

    def num(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    def row(label: str, key: str, level: str) -> str:
        cells = []
        for c in CLASSES:
            values = [r if level == "all" else r["by_band"][level] for r in realisms]
            cells.append(" / ".join(num(v[key][c]) for v in values))
        return f"{label:16}" + "".join(f"{cell:>{width}}" for cell in cells)

    levels = ["all", *realisms[0]["by_band"]]
    head = "".join(f"{c:>{width}}" for c in CLASSES)
    lines = [
        f"{'length pred/GT':16}{head}",
        *(row(f"{lv} m" if lv != "all" else lv, "length_ratio", lv) for lv in levels),
    ]
    lines += ["", f"{'fragments/100m':16}{head}"]
    lines += [row(f"{lv} m" if lv != "all" else lv, "fragments_per_100m", lv) for lv in levels]
    lines.append(
        f"{'(GT itself)':16}" + "".join(f"{num(realisms[0]['gt_fragments_per_100m'][c]):>{width}}" for c in CLASSES)
    )
    lines.append(f"(realism{which}: skeleton length ratio, pieces per 100 m of GT skeleton; - = no GT)")
    return lines


def _mean(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None]
    return sum(finite) / len(finite) if finite else None


def _header(result: dict[str, Any], note: str = "") -> str:
    cfg = result["config"]
    what = {PRETRAIN: "   MAE reconstruction of masked GT"}.get(result.get("kind", ""), "")
    return (
        f"samples: {result['samples']}   canvas: {cfg['range_m'][0]:g} x {cfg['range_m'][1]:g} m at "
        f"{cfg['resolution_m']:g} m/px   SD input: {result.get('sd_mode', 'cached')}{what}{note}"
    )


def _format_pair(s: dict[str, Any], sh: dict[str, Any]) -> str:
    """S and S+H of a refine run side by side: each cell ``S / S+H`` (percent)."""
    from sdprior.classes import CLASSES

    def cell(a: float | None, b: float | None) -> str:
        return f"{_pct(a):>7} / {_pct(b):<7}"

    columns = (*CLASSES, "mean")
    head = "  ".join(f"{c:^17}" for c in columns)
    overall = [cell(s["iou"][c], sh["iou"][c]) for c in CLASSES] + [cell(s["miou"], sh["miou"])]
    lines = [
        _header(s, "   S = SD branch alone, S+H = refined by the HD prior"),
        "",
        f"{'IoU (%) S / S+H':16}" + head,
        f"{'all':16}" + "  ".join(overall),
    ]
    for label, values in s["iou_by_band"].items():
        other = sh["iou_by_band"][label]
        lines.append(f"{label + ' m':16}" + "  ".join(cell(values[c], other[c]) for c in columns))
    if s.get("ap") is not None and sh.get("ap") is not None:
        lines += ["", f"{'AP (%) S / S+H':16}" + head]
        for t in s["config"]["thresholds_m"]:
            key = f"{t:g}"
            a = [s["ap"][c][key] for c in CLASSES]
            b = [sh["ap"][c][key] for c in CLASSES]
            cells = [cell(x, y) for x, y in zip([*a, _mean(a)], [*b, _mean(b)])]
            lines.append(f"{'CD < ' + key + ' m':16}" + "  ".join(cells))
        lines.append(f"mAP: S {_pct(s['map'])}   S+H {_pct(sh['map'])}")
    if s.get("realism") is not None and sh.get("realism") is not None:
        lines += ["", *_realism_lines([s["realism"], sh["realism"]], 19, " S / S+H")]
    lines.append("")
    if s.get("fps") and sh.get("fps"):
        lines.append(f"forward: S {s['fps']:.2f} FPS, S+H {sh['fps']:.2f} FPS (batch 1, median)")
    else:
        lines.append("forward: not timed")
    return "\n".join(line.rstrip() for line in lines)
