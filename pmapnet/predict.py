"""``pmapnet predict``: a run's prediction rasters on a cache, and pictures of them.

Output directory::

    OUT/pred.npy        (N, 4, H, W) float16: soft-max probabilities of (background, divider,
                        ped_crossing, boundary) per pixel, samples in the cache's index order
                        (``sdprior eval-rasters OUT/pred.npy CACHE`` scores it: arg-max, background first)
    OUT/predict.json    what was predicted: run, step, cache, grid, SD input, sample ids (pred.npy's rows)
    OUT/png/NNNNN.png   with --png: sample NNNNN (its cache index) as four panels side by side — SD prior,
                        the BEV input (the observed source's class raster, labelled SIMULATED; the
                        mean |feature| of cached BEV features; nothing for sd-only), prediction, ground truth

Every file is written atomically (a temporary file renamed over the target).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sdprior.atomicio import atomic_path, write_json_atomic
from sdprior.classes import CLASSES
from sdprior.errors import OutputError

from .evaluate import eval_dataset, iter_predictions, load_run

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
) -> dict[str, Any]:
    """Write ``pred.npy`` (and with ``png`` up to ``png_limit`` pictures; None = all) for ``cache`` into
    ``out``; returns the ``predict.json`` object. The cache needs no ground truth (its panel is then empty)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file; --out is a directory")
    run = load_run(run_dir, device)
    dataset = eval_dataset(run, cache, sd, shift, bev_dir, require_gt=False)
    n = len(dataset)
    h, w = run.grid.shape
    out.mkdir(parents=True, exist_ok=True)
    written_png = 0
    limit = n if png_limit is None else max(0, int(png_limit))
    with atomic_path(out / "pred.npy", suffix=".npy") as tmp:
        pred = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=(n, len(PRED_CHANNELS), h, w))
        start = 0
        for probs, batch, outputs in iter_predictions(run, dataset, batch_size):
            stop = start + probs.shape[0]
            pred[start:stop] = probs
            if png and written_png < limit:
                for k in range(probs.shape[0]):
                    if written_png >= limit:
                        break
                    index = int(batch["index"][k])
                    _save_panels(
                        out / "png" / f"{index:05d}.png",
                        run,
                        dataset,
                        {name: v[k].numpy() for name, v in batch.items() if v.ndim > 1},
                        {name: v[k].numpy() for name, v in outputs.items()},
                        probs[k],
                        dataset.cache.sample_ids[index],
                    )
                    written_png += 1
            start = stop
        pred.flush()
        del pred
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
    info = {
        "format": "pmapnet-predictions",
        "run": str(Path(run_dir).resolve()),
        "step": run.step,
        "cache": str(Path(cache).resolve()),
        "grid": run.grid.to_dict(),
        "sd_mode": sd,
        "pred": {
            "file": "pred.npy",
            "shape": [n, len(PRED_CHANNELS), h, w],
            "dtype": "float16",
            "channels": list(PRED_CHANNELS),
            "values": "soft-max probabilities over the channels; the prediction is their arg-max",
        },
        "png": written_png,
        "sample_ids": list(dataset.cache.sample_ids),
    }
    write_json_atomic(out / "predict.json", info)
    return info


def _save_panels(
    path: Path,
    run: Any,
    dataset: Any,
    item: dict[str, np.ndarray],
    outputs: dict[str, np.ndarray],
    probs: np.ndarray,
    sample_id: str,
) -> None:
    """One PNG: SD prior | BEV input | prediction | ground truth (sdprior's raster colours)."""
    import cv2

    from sdprior.raster.png import render_sample

    scale = max(1, int(round(400 / run.grid.width)))
    label = np.argmax(probs.astype(np.float32), axis=0)
    pred_masks = (label[None] == np.arange(1, len(PRED_CHANNELS))[:, None, None]).astype(np.uint8)
    sd = item["sd"]
    if dataset.spec.channels != "distance":  # 0/1 planes (float32 in the batch): sdprior's line colours
        sd = (sd > 0).astype(np.uint8)
    panels = [(render_sample(sd if run.config.model.uses_sd else np.zeros_like(sd), None, scale), _sd_title(run))]
    source = run.config.model.bev_source
    if source == "observed" and "observation" in outputs:
        observed = (outputs["observation"][: len(CLASSES)] >= 0.5).astype(np.uint8)
        panels.append((render_sample(observed, None, scale), "observed BEV (SIMULATED from GT)"))
    elif source == "cached" and "bev" in item:
        energy = np.abs(item["bev"]).mean(axis=0, keepdims=True).astype(np.float32)
        panels.append((render_sample(energy.max() - energy, None, scale), "cached BEV features (mean |f|)"))
    panels.append((render_sample(pred_masks, None, scale), "prediction"))
    gt = item.get("gt")
    gt_masks = (gt > 0).astype(np.uint8) if gt is not None else np.zeros_like(pred_masks)
    panels.append((render_sample(gt_masks, None, scale), "ground truth" if gt is not None else "no ground truth"))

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


def _sd_title(run: Any) -> str:
    return "SD prior" if run.config.model.uses_sd else "SD prior (not used: fusion none)"


def _strip(text: str, width: int, height: int = 24) -> np.ndarray:
    import cv2

    strip = np.full((height, width, 3), 20, dtype=np.uint8)
    cv2.putText(strip, text, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return strip
