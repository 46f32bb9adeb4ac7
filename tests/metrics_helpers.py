"""Seeded synthetic map rasters shared by the metrics tests (test_metrics_*.py)."""

from __future__ import annotations

import cv2
import numpy as np


def synthetic_rasters(seed: int, n: int, shape=(200, 400), thickness: int = 5, max_lines: int = 3) -> np.ndarray:
    """Synthetic GT (n, 3, H, W) uint8: 1 to ``max_lines`` random thick polylines per class and sample."""
    rng = np.random.default_rng(seed)
    h, w = shape
    out = np.zeros((n, 3, h, w), np.uint8)
    for i in range(n):
        for c in range(3):
            for _ in range(rng.integers(1, max_lines + 1)):
                pts = rng.integers([0, 0], [w, h], size=(rng.integers(2, 4), 2)).astype(np.int32)
                cv2.polylines(out[i, c], [pts], False, 1, thickness)
    return out


def regression_input() -> tuple[np.ndarray, np.ndarray]:
    """Seeded (scores, gt) of the figures pinned to sdprior 0.1: 5 samples of 100 x 200 px (60 x 30 m at
    0.3 m), 1-3 polylines 3 px thick per class; float32 scores on the ground truth shifted by (1, 2) px
    (0.5-1.0 on it, 0-0.45 elsewhere) and one 0.7 blob per sample."""
    rng = np.random.default_rng(2024)
    n, h, w = 5, 100, 200
    gt = np.zeros((n, 3, h, w), np.uint8)
    for i in range(n):
        for c in range(3):
            for _ in range(rng.integers(1, 4)):
                pts = rng.integers([0, 0], [w, h], size=(rng.integers(2, 4), 2)).astype(np.int32)
                cv2.polylines(gt[i, c], [pts], False, 1, 3)
    shifted = np.roll(gt, (1, 2), axis=(2, 3))
    noise = rng.random(gt.shape, dtype=np.float32)
    scores = np.where(shifted > 0, 0.5 + 0.5 * noise, 0.45 * noise).astype(np.float32)
    for i in range(n):
        cv2.circle(scores[i, i % 3], (int(rng.integers(0, w)), int(rng.integers(0, h))), 3, 0.7, -1)
    return scores, gt


def instance_input() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeded (pred, gt, confidence table) of instance-id rasters pinned to sdprior 0.1: 3 samples of
    100 x 200 px, 1-3 instances per class (ids 1..), pred = gt shifted by (2, 3) px, table (3, 3, 5)."""
    rng = np.random.default_rng(77)
    n, h, w = 3, 100, 200
    gt = np.zeros((n, 3, h, w), np.int32)
    for i in range(n):
        for c in range(3):
            for k in range(1, rng.integers(2, 5)):
                pts = rng.integers([0, 0], [w, h], size=(rng.integers(2, 4), 2)).astype(np.int32)
                cv2.polylines(gt[i, c], [pts], False, k, 3)
    pred = np.roll(gt, (2, 3), axis=(2, 3))
    return pred, gt, rng.random((n, 3, 5))
