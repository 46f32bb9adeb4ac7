"""Metric throughput: IoU (+ distance bands) and vectorised Chamfer AP on synthetic map rasters.

Synthetic, seeded data (120 x 60 m at 0.3 m = 200 x 400 px, 5 px lines): per sample 2-4 dividers and
2 boundaries running roughly forward across the patch, 0-2 short ped-crossing edges across the road;
predictions are the ground truth shifted by up to 2 px in each direction, with random blobs added and,
in 30% of the class masks, a stretch erased. Samples are generated batch by batch (not timed), so
1,000+ samples need little memory. Times the metric calls only and prints samples/s: overall and the
median over batches.

Usage: .venv/bin/python benchmarks/metrics.py [--samples 1000] [--batch 50] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from sdprior.metrics import APAccumulator, IoUAccumulator  # noqa: E402

H, W, RANGE_M, RES = 200, 400, (120.0, 60.0), 0.3


def _curve(rng: np.random.Generator, y0: float, wiggle: float) -> np.ndarray:
    x = np.linspace(-5, W + 5, 12)
    y = y0 + np.cumsum(rng.normal(0, wiggle, x.size))
    return np.stack([x, y], axis=1)


def make_batch(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(gt, pred): (n, 3, H, W) uint8 masks."""
    gt = np.zeros((n, 3, H, W), np.uint8)
    pred = np.zeros_like(gt)
    for i in range(n):
        centre = rng.uniform(70, 130)
        half = rng.uniform(25, 60)
        for y0 in (centre - half, centre + half):  # road boundaries
            cv2.polylines(gt[i, 2], [np.round(_curve(rng, y0, 2.0)).astype(np.int32)], False, 1, 5)
        for y0 in np.linspace(centre - half, centre + half, rng.integers(2, 5) + 2)[1:-1]:  # lane dividers
            cv2.polylines(gt[i, 0], [np.round(_curve(rng, y0, 1.0)).astype(np.int32)], False, 1, 5)
        for _ in range(rng.integers(0, 3)):  # ped crossing: two edges across the road
            x = rng.uniform(40, W - 60)
            for dx in (0, 12):
                pts = np.array([[x + dx, centre - half], [x + dx + rng.normal(0, 3), centre + half]])
                cv2.polylines(gt[i, 1], [np.round(pts).astype(np.int32)], False, 1, 5)
        dy, dx = rng.integers(-2, 3, 2)
        pred[i] = np.roll(gt[i], (dy, dx), axis=(1, 2))
        for c in range(3):
            for _ in range(rng.integers(0, 4)):  # false-positive blobs
                cv2.circle(
                    pred[i, c], tuple(int(v) for v in rng.integers([0, 0], [W, H])), int(rng.integers(2, 6)), 1, -1
                )
            if rng.random() < 0.3:  # a missed stretch (splits the lines it crosses)
                x0, y0 = int(rng.integers(0, W - 40)), int(rng.integers(0, H - 40))
                pred[i, c, y0 : y0 + 40, x0 : x0 + int(rng.integers(10, 40))] = 0
    return gt, pred


def probabilities(rng: np.random.Generator, masks: np.ndarray) -> np.ndarray:
    """Float scores: 0.5-1.0 on the mask, 0-0.4 elsewhere."""
    noise = rng.random(masks.shape, dtype=np.float32)
    return np.where(masks > 0, 0.5 + 0.5 * noise, 0.4 * noise).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    iou = IoUAccumulator(RANGE_M, RES)
    ap = APAccumulator(RANGE_M, RES)
    ap_scores = APAccumulator(RANGE_M, RES)
    times: dict[str, list[float]] = {"iou": [], "ap": [], "ap_scores": []}
    sizes: list[int] = []
    done = 0
    while done < args.samples:
        n = min(args.batch, args.samples - done)
        gt, pred = make_batch(rng, n)
        scores = probabilities(rng, pred)
        for name, update, p in (
            ("iou", iou.update, pred),
            ("ap", ap.update, pred),
            ("ap_scores", ap_scores.update, scores),
        ):
            start = time.perf_counter()
            update(p, gt)
            times[name].append(time.perf_counter() - start)
        sizes.append(n)
        done += n

    total = sum(sizes)
    labels = {
        "iou": "IoU + 4 distance bands (uint8 masks)",
        "ap": "vectorised AP, 3 thresholds (uint8 masks, confidence 1)",
        "ap_scores": "vectorised AP, 3 thresholds (float scores, mean-probability confidence)",
    }
    print(
        f"{total} synthetic samples, 3 x {H} x {W} px (120 x 60 m at 0.3 m), batches of {args.batch}, seed {args.seed}"
    )
    rates = {}
    for name, label in labels.items():
        rates[name] = total / sum(times[name])
        median = statistics.median(s / t for s, t in zip(sizes, times[name]))
        print(f"  {label:72} {rates[name]:9.1f} samples/s overall, {median:9.1f} median per batch")
    print(f"  ratio IoU / AP (masks): {rates['iou'] / rates['ap']:.0f}x")
    r_iou, r_ap = iou.compute(), ap.compute()
    print(
        f"  sanity: mIoU {100 * r_iou.miou:.2f}, mAP {100 * r_ap.map:.2f} (masks), {100 * ap_scores.compute().map:.2f} (scores); "
        f"GT instances per sample {r_ap.n_gt.sum() / total:.1f}, predicted {r_ap.n_pred.sum() / total:.1f}"
    )


if __name__ == "__main__":
    main()
