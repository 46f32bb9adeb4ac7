"""A run's per-step log, plotted: loss (and its terms), gradient norm, learning rate and samples/s against
the optimizer step, from ``RUN/steps.csv`` (and the epochs' validation mIoU from ``RUN/metrics.csv``).

With ``--run RUN`` it plots that run (while it trains, too: steps.csv is flushed row by row). Without it
it first trains a short run on the README quick-start's cache (the nuScenes-format fixture, train = val:
a check of the log, not a result) with ``configs/cpu-small.toml``, logging every step, and plots that.
Prints the figures it plotted (medians) and writes a PNG (OpenCV drawing: no plotting library needed).

Usage: .venv/bin/python benchmarks/training_log.py [--run RUN] [--steps 60] [--out docs/steps.png]
"""

from __future__ import annotations

import argparse
import csv
import math
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
WORK = REPO / "benchmarks" / "_work" / "training_log"

#: (column, label, BGR colour) of the loss panel: the total and P-MapNet's terms
LOSS_SERIES = (
    ("loss", "loss (total)", (255, 255, 255)),
    ("seg", "seg", (60, 60, 255)),
    ("var", "emb. var", (255, 120, 40)),
    ("dist", "emb. dist", (80, 220, 80)),
    ("direction", "direction", (0, 215, 255)),
)
PANEL_W, PANEL_H, MARGIN = 560, 260, 54


def _floats(rows: list[dict[str, str]], column: str) -> np.ndarray:
    return np.array([float(r[column]) if r.get(column) not in (None, "") else math.nan for r in rows])


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _panel(
    title: str, x: np.ndarray, series: list[tuple[np.ndarray, str, tuple[int, int, int]]], log_y: bool = False
) -> np.ndarray:
    """One chart: the series against x, axes with min/max labels, a legend."""
    img = np.full((PANEL_H, PANEL_W, 3), 30, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (8, 18), font, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    ys = [y for y, _, _ in series]
    finite = np.concatenate([y[np.isfinite(y)] for y in ys]) if ys else np.array([])
    if log_y:
        finite = finite[finite > 0]
    if finite.size == 0 or x.size == 0:
        cv2.putText(img, "(no values)", (MARGIN, PANEL_H // 2), font, 0.5, (200, 200, 200), 1, cv2.LINE_AA)
        return img
    lo, hi = float(finite.min()), float(finite.max())
    tf = np.log10 if log_y else (lambda v: v)
    tlo, thi = tf(lo), tf(hi)
    if thi - tlo < 1e-12:
        tlo, thi = tlo - 0.5, thi + 0.5
    x0, x1 = float(x.min()), float(max(x.max(), x.min() + 1))
    left, right, top, bottom = MARGIN, PANEL_W - 12, 30, PANEL_H - 34
    cv2.rectangle(img, (left, top), (right, bottom), (90, 90, 90), 1)

    def px(xv: np.ndarray, yv: np.ndarray) -> np.ndarray:
        u = left + (xv - x0) / (x1 - x0) * (right - left)
        with np.errstate(divide="ignore", invalid="ignore"):
            v = bottom - (tf(yv) - tlo) / (thi - tlo) * (bottom - top)
        return np.stack([u, v], axis=1)

    for y, _, colour in series:
        ok = np.isfinite(y) & ((y > 0) if log_y else True)
        if ok.sum() >= 2:
            pts = np.round(px(x[ok], y[ok]) * 4).astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA, shift=2)
        elif ok.sum() == 1:
            u, v = px(x[ok], y[ok])[0]
            cv2.circle(img, (int(u), int(v)), 3, colour, -1)
    cv2.putText(img, f"{hi:.3g}", (4, top + 10), font, 0.38, (200, 200, 200), 1, cv2.LINE_AA)
    cv2.putText(img, f"{lo:.3g}", (4, bottom), font, 0.38, (200, 200, 200), 1, cv2.LINE_AA)
    cv2.putText(img, f"step {x0:g}", (left, bottom + 14), font, 0.38, (200, 200, 200), 1, cv2.LINE_AA)
    cv2.putText(img, f"{x1:g}", (right - 30, bottom + 14), font, 0.38, (200, 200, 200), 1, cv2.LINE_AA)
    lx = left + 4
    for _, label, colour in series:
        cv2.line(img, (lx, PANEL_H - 9), (lx + 16, PANEL_H - 9), colour, 2)
        cv2.putText(img, label, (lx + 20, PANEL_H - 5), font, 0.38, (230, 230, 230), 1, cv2.LINE_AA)
        lx += 26 + 7 * len(label)
    if log_y:
        cv2.putText(img, "log scale", (right - 70, 18), font, 0.38, (200, 200, 200), 1, cv2.LINE_AA)
    return img


def plot(run: Path, out: Path) -> dict[str, float]:
    """Draw ``run``'s steps.csv (and metrics.csv's validation mIoU) into ``out``; returns the medians shown."""
    rows = read_csv(run / "steps.csv")
    if not rows:
        raise SystemExit(f"{run}/steps.csv has no rows yet")
    step = _floats(rows, "step")
    panels = [
        _panel(
            "loss and its terms (rank 0's batch)",
            step,
            [(_floats(rows, c), label, colour) for c, label, colour in LOSS_SERIES],
        ),
        _panel(
            "gradient norm (before clipping)", step, [(_floats(rows, "grad_norm"), "grad norm", (80, 220, 80))], True
        ),
        _panel("learning rate", step, [(_floats(rows, "lr"), "lr", (0, 215, 255))]),
        _panel("samples/s (epoch so far)", step, [(_floats(rows, "samples_per_s"), "samples/s", (255, 120, 40))]),
    ]
    metrics = read_csv(run / "metrics.csv") if (run / "metrics.csv").exists() else []
    val = [r for r in metrics if r.get("val_miou") not in (None, "")]
    if val:
        x = np.array([float(r.get("step") or r["epoch"]) for r in val])
        panels.append(_panel("validation mIoU", x, [(_floats(val, "val_miou"), "val mIoU", (255, 255, 255))]))
    while len(panels) % 2:
        panels.append(np.full((PANEL_H, PANEL_W, 3), 20, np.uint8))
    grid = np.concatenate([np.concatenate(panels[i : i + 2], axis=1) for i in range(0, len(panels), 2)], axis=0)
    header = np.full((30, grid.shape[1], 3), 20, np.uint8)
    text = f"{run.name}: steps.csv, {len(rows)} rows (steps {int(step.min())}..{int(step.max())})"
    cv2.putText(header, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    if not cv2.imwrite(str(tmp), np.concatenate([header, grid], axis=0)):
        raise SystemExit(f"cannot write {out}")
    tmp.replace(out)

    def median(column: str) -> float:
        v = _floats(rows, column)
        v = v[np.isfinite(v)]
        return float(statistics.median(v)) if v.size else math.nan

    return {
        "rows": float(len(rows)),
        "first_loss": float(_floats(rows, "loss")[0]),
        "last_loss": float(_floats(rows, "loss")[-1]),
        "median_grad_norm": median("grad_norm"),
        "median_samples_per_s": median("samples_per_s"),
    }


def short_run(steps: int) -> Path:
    """Train ``steps`` steps on the quick-start fixture cache, logging every step (rebuilt from scratch)."""
    cache, run = WORK / "cache", WORK / "run"
    if not (cache / "manifest.json").exists():
        subprocess.run(
            [BIN / "sdprior", "cache", "--dataroot", REPO / "fixtures" / "nuscenes", "--hdmap", "auto", "--instances",
             "--directions", "--out", cache], check=True)  # fmt: skip
    shutil.rmtree(run, ignore_errors=True)
    subprocess.run(
        [BIN / "pmapnet", "train", "--train-cache", cache, "--val-cache", cache, "--config",
         REPO / "configs" / "cpu-small.toml", "--max-steps", str(steps), "--set", "train.log_every=1",
         "--out", run], check=True)  # fmt: skip
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, help="plot this run directory (default: train a short run first)")
    parser.add_argument("--steps", type=int, default=60, help="steps of the short run (default 60)")
    parser.add_argument("--out", type=Path, default=WORK / "steps.png", help="the PNG to write")
    args = parser.parse_args()
    run = args.run or short_run(args.steps)
    figures = plot(run, args.out)
    for key, value in figures.items():
        print(f"{key:>22}: {value:.4g}")
    print(f"{'picture':>22}: {args.out}")


if __name__ == "__main__":
    main()
