"""``pmapnet predict``: a run's prediction rasters on a cache, and pictures of them.

Output directory::

    OUT/pred.npy        (N, 4, H, W) float16: soft-max probabilities of (background, divider,
                        ped_crossing, boundary) per pixel, samples in the cache's index order
                        (``sdprior eval-rasters OUT/pred.npy CACHE`` scores it: arg-max, background first)
    OUT/pred_S.npy      refine runs only: the same for S, the SD branch's initial prediction (pred.npy
                        then holds S+H, the prediction refined by the HD prior); one forward gives both
    OUT/predict.json    what was predicted: run, kind, step, cache, grid, SD input, sample ids (pred.npy's rows)
    OUT/vectors.parquet with --vectors: the map elements of every sample (pmapnet.vectorize's post-processing
                        of the three heads; sdprior.vectors' GeoParquet: sample_id, class, score, geometry in
                        the ego frame, geometry_city in the city frame's CRS from the cache's poses)
    OUT/png/NNNNN.png   with --png: sample NNNNN (its cache index) as panels side by side — SD prior,
                        the BEV input (the observed source's class raster, labelled SIMULATED; the
                        mean |feature| of cached BEV features; nothing for sd-only), prediction (a
                        refine run: S, then S+H), ground truth; with --vectors the predicted vectors are
                        drawn over the prediction and the ground truth

Every file is written atomically (a temporary file renamed over the target). An MAE pre-training run
(kind ``mae-pretrain``) predicts no HD map from a prior and is refused (``pmapnet eval`` scores its
reconstruction of masked ground truth).
"""

from __future__ import annotations

import os
import shutil
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from sdprior.atomicio import atomic_path, write_json_atomic
from sdprior.classes import CLASSES
from sdprior.errors import OutputError

from .errors import ConfigError
from .evaluate import eval_dataset, iter_outputs, load_run
from .runs.kinds import KINDS
from .scoring import predictions

#: channel order of pred.npy
PRED_CHANNELS = ("background", *CLASSES)


def predict_run(
    run_dir: str | Path,
    cache: str | Path,
    out: str | Path,
    *,
    png: bool = False,
    png_limit: int | None = None,
    device: str = "auto",
    batch_size: int = 4,
    bev_dir: str | Path | None = None,
    sd: str = "cached",
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0),
    verify: bool = True,
    checkpoint: str | Path | None = None,
    vectors: bool = False,
    vectorize: Any = None,
) -> dict[str, Any]:
    """Write ``pred.npy`` (a refine run: S+H, and ``pred_S.npy``: S) and with ``png`` up to ``png_limit``
    pictures (None = all) for ``cache`` into ``out``; returns the ``predict.json`` object. The cache needs
    no ground truth (its panel is then empty). An MAE pre-training run is refused (RunError).
    ``verify``: check the cache's chunks against its manifest first. ``checkpoint``: which checkpoint of
    the run (``"last"``, the default; ``"best"``; a file: :func:`pmapnet.evaluate.load_run`). Space for
    the arrays is reserved before they are written (a full disk is a one-line error, never a crash in the middle).
    ``vectors``: also write ``vectors.parquet`` (post-processing parameters ``vectorize``, a
    :class:`~pmapnet.config.vectorize.VectorizeConfig`; default P-MapNet's)."""
    out = Path(out)
    if png_limit is not None and not png:
        raise ConfigError(f"png_limit = {png_limit} is given but png is not: no picture is written", key="png_limit")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file; the prediction output is a directory")
    hint = " ('pmapnet eval' scores a pre-training run's reconstruction of masked GT)"
    predicting = tuple(name for name, kind in KINDS.items() if kind.predicts)
    run = load_run(run_dir, device, kinds=predicting, command="predict", hint=hint, checkpoint=checkpoint)
    dataset = eval_dataset(run, cache, sd, shift, bev_dir, require_gt=False, verify=verify)
    n = len(dataset)
    h, w = run.grid.shape
    # file -> output key of its segmentation logits (pred.npy: the run's final prediction, S+H if refined)
    files = {name: key for name, key, _ in run.kind.predicts}
    out.mkdir(parents=True, exist_ok=True)
    written_png = 0
    limit = n if png_limit is None else max(0, int(png_limit))
    shape = (n, len(PRED_CHANNELS), h, w)
    collector = _collector(run, dataset, vectorize) if vectors else None
    with ExitStack() as stack:
        tmps = {name: stack.enter_context(atomic_path(out / name, suffix=".npy")) for name in files}
        arrays = {name: _reserved_memmap(tmp, out / name, shape) for name, tmp in tmps.items()}
        start = 0
        for batch, outputs in iter_outputs(run, dataset, batch_size):
            probs = {name: predictions(outputs[key]) for name, key in files.items()}
            stop = start + probs["pred.npy"].shape[0]
            for name, array in arrays.items():
                array[start:stop] = probs[name]
            drawn = collector.update(outputs, batch) if collector is not None else None
            for k in range(stop - start):
                if not png or written_png >= limit:
                    break
                index = int(batch["index"][k])
                shown = [(probs["pred.npy"][k], "prediction")]
                if "pred_S.npy" in probs:
                    shown = [(probs["pred_S.npy"][k], "S (SD branch)"), (probs["pred.npy"][k], "S+H (refined)")]
                _save_panels(
                    out / "png" / f"{index:05d}.png",
                    run,
                    dataset,
                    {name: v[k].numpy() for name, v in batch.items() if v.ndim > 1},
                    {name: v[k].numpy() for name, v in outputs.items()},
                    shown,
                    dataset.cache.sample_ids[index],
                    None if drawn is None else drawn[k],
                )
                written_png += 1
            start = stop
        while arrays:  # flush and drop every memmap before the files are synced and renamed
            arrays.popitem()[1].flush()
        for tmp in tmps.values():
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
    info: dict[str, Any] = {
        "format": "pmapnet-predictions",
        "run": str(Path(run_dir).resolve()),
        "kind": run.kind.name,
        "step": run.step,
        "checkpoint": str(Path(run.checkpoint).resolve()) if run.checkpoint else None,
        "cache": str(Path(cache).resolve()),
        "grid": run.grid.to_dict(),
        "sd_mode": sd,
    }
    for name, _, what in run.kind.predicts:
        info[name.removesuffix(".npy")] = _pred_info(name, shape, what or None)
    info["png"] = written_png
    if collector is not None:
        info["vectors"] = _write_vectors(out, collector, dataset)
    info["sample_ids"] = list(dataset.cache.sample_ids)
    write_json_atomic(out / "predict.json", info)
    return info


def _collector(run: Any, dataset: Any, vectorize: Any) -> Any:
    from .vectors import VectorCollector, VectorizeConfig

    return VectorCollector(run.grid, vectorize or VectorizeConfig(), dataset.cache.sample_ids)


def _write_vectors(out: Path, collector: Any, dataset: Any) -> dict[str, Any]:
    from sdprior.vectors import write_vectors

    from .vectors import VECTORS_FILE

    write_vectors(out / VECTORS_FILE, collector.frame(dataset.cache))
    return {"file": VECTORS_FILE, **collector.timing(), "vectorize": collector.cfg.to_dict()}


def _reserved_memmap(tmp: Path, target: Path, shape: tuple[int, ...]) -> np.memmap:
    """An .npy memory map of float16 ``shape`` at ``tmp`` whose disk blocks are allocated up front: on a full
    disk writing through a memory map dies by SIGBUS, so the space is claimed (posix_fallocate) first and a
    lack of it is a one-line OutputError."""
    array = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=shape)
    size = os.path.getsize(tmp)
    try:
        with open(tmp, "rb+") as fh:
            if hasattr(os, "posix_fallocate"):
                os.posix_fallocate(fh.fileno(), 0, size)
    except OSError as exc:
        del array
        free = shutil.disk_usage(tmp.parent).free
        raise OutputError(
            f"cannot write {target}: {exc.strerror or exc} (it needs {size / 2**20:,.1f} MB, {free / 2**20:,.1f} MB free)"
        ) from None
    return array


def _pred_info(name: str, shape: tuple[int, ...], what: str | None) -> dict[str, Any]:
    info: dict[str, Any] = {
        "file": name,
        "shape": list(shape),
        "dtype": "float16",
        "channels": list(PRED_CHANNELS),
        "values": "soft-max probabilities over the channels; the prediction is their arg-max",
    }
    if what is not None:
        info["output"] = what
    return info


def _save_panels(
    path: Path,
    run: Any,
    dataset: Any,
    item: dict[str, np.ndarray],
    outputs: dict[str, np.ndarray],
    shown: list[tuple[np.ndarray, str]],
    sample_id: str,
    elements: list[Any] | None = None,
) -> None:
    """One PNG: SD prior | BEV input | the predictions ``shown`` ((4, H, W) probabilities, title) | ground
    truth (sdprior's raster colours); ``elements`` (the sample's predicted vectors) are drawn over the
    last prediction and the ground truth."""
    import cv2

    from sdprior.raster.png import render_sample

    scale = max(1, int(round(400 / run.grid.width)))
    classes = np.arange(1, len(PRED_CHANNELS))[:, None, None]
    pred_masks = [
        ((np.argmax(p.astype(np.float32), axis=0)[None] == classes).astype(np.uint8), title) for p, title in shown
    ]
    sd = item["sd"]
    if dataset.spec.channels != "distance":  # 0/1 planes (float32 in the batch): sdprior's line colours
        sd = (sd > 0).astype(np.uint8)
    panels = [(render_sample(sd if _uses_sd(run) else np.zeros_like(sd), None, scale), _sd_title(run))]
    if "observation" in outputs:
        observed = (outputs["observation"][: len(CLASSES)] >= 0.5).astype(np.uint8)
        panels.append((render_sample(observed, None, scale), "observed BEV (SIMULATED from GT)"))
    elif "bev" in item:
        energy = np.abs(item["bev"]).mean(axis=0, keepdims=True).astype(np.float32)
        panels.append((render_sample(energy.max() - energy, None, scale), "cached BEV features (mean |f|)"))
    panels += [(render_sample(masks, None, scale), title) for masks, title in pred_masks]
    gt = item.get("gt")
    gt_masks = (gt > 0).astype(np.uint8) if gt is not None else np.zeros_like(pred_masks[0][0])
    panels.append((render_sample(gt_masks, None, scale), "ground truth" if gt is not None else "no ground truth"))
    if elements is not None:
        from .vectors import draw_elements

        for k in (-2, -1):  # the (final) prediction and the ground truth
            tile, title = panels[k]
            panels[k] = (draw_elements(tile, elements, run.grid, scale), f"{title} + predicted vectors")

    gap = 6
    tiles = [np.concatenate([_strip(title, tile.shape[1]), tile], axis=0) for tile, title in panels]
    height = max(t.shape[0] for t in tiles)
    row = [np.full((height, gap, 3), 20, np.uint8)]
    for t in tiles:
        row += [t, np.full((height, gap, 3), 20, np.uint8)]
    image = np.concatenate(row, axis=1)
    image = np.concatenate(
        [_strip(f"sample {sample_id}  -  run step {run.step}", image.shape[1]), image, _legend(image.shape[1])],
        axis=0,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OutputError(f"cannot write {path}: OpenCV could not encode the PNG")


def _legend(width: int, height: int = 26) -> np.ndarray:
    """Colour swatches of the HD classes (the colours sdprior's ``render_sample`` gives them)."""
    import cv2

    from sdprior.raster.png import render_sample

    strip = np.full((height, width, 3), 20, dtype=np.uint8)
    x = 6
    for c, name in enumerate(CLASSES):
        one_hot = np.zeros((len(CLASSES), 1, 1), np.uint8)
        one_hot[c] = 1
        colour = tuple(int(v) for v in render_sample(one_hot)[0, 0])
        cv2.rectangle(strip, (x, 7), (x + 16, height - 7), colour, -1)
        cv2.putText(strip, name, (x + 22, height - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        x += 40 + 9 * len(name)
    note = "forward (+x) to the right, left (+y) up"
    cv2.putText(strip, note, (x + 20, height - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1, cv2.LINE_AA)
    return strip


def _uses_sd(run: Any) -> bool:
    model = getattr(run.model, "sd_model", run.model)
    return bool(model.uses_sd)


def _sd_title(run: Any) -> str:
    return "SD prior" if _uses_sd(run) else f"SD prior (not used: fusion {run.config.model.fusion})"


def _strip(text: str, width: int, height: int = 24) -> np.ndarray:
    import cv2

    strip = np.full((height, width, 3), 20, dtype=np.uint8)
    cv2.putText(strip, text, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return strip
