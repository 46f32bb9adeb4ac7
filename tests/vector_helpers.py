"""Helpers of the vector tests: tiny hand-made frames and the fixtures' ground-truth vectors (built once)."""

from __future__ import annotations

from functools import cache

import numpy as np
from conftest import AV2_LOG, BOSTON_MAP, NUSCENES_ROOT


def seg(x0: float, x1: float, y: float = 0.0) -> list[list[float]]:
    """A straight segment along ego x at lateral offset ``y`` (metres)."""
    return [[x0, y], [x1, y]]


def frames(pred: dict, gt: dict):
    """(PRED, GT) vector frames of hand-made samples: {sample: [(class, points[, score])...]}."""
    from sdprior.vectors import vectors_frame

    return vectors_frame(pred, role="pred"), vectors_frame(gt, role="gt")


def ap(pred: dict, gt: dict, protocol: str, cls: str = "divider", **kw) -> dict:
    """The ``{"0.5", "1.0", "1.5"}`` APs of one class of hand-made samples."""
    from sdprior.metrics.vector_eval import evaluate_vectors

    p, g = frames(pred, gt)
    return evaluate_vectors(p, g, protocol, **kw)["ap"][cls]


@cache
def nuscenes_gt(n: int | None = None):
    """GT vectors of the nuScenes fixture's samples (Boston map expansion), 60 x 30 m; the first ``n``."""
    import pandas as pd

    from sdprior.grid import EgoGrid
    from sdprior.hdmap import load_hdmap
    from sdprior.vectors import gt_vectors

    poses = pd.read_csv(NUSCENES_ROOT / "fixture_poses.csv")[:n]
    return gt_vectors(
        load_hdmap(BOSTON_MAP),
        poses[["x", "y", "yaw_deg"]].to_numpy(),
        poses["sample_id"].tolist(),
        EgoGrid.make((60, 30), 0.15),
    )


@cache
def av2_gt(n: int = 40, stride: int = 60):
    """GT vectors of every ``stride``-th pose of the Argoverse 2 fixture log (the first ``n``), 60 x 30 m."""
    from sdprior.grid import EgoGrid
    from sdprior.hdmap import load_hdmap
    from sdprior.poses.av2 import AV2Log
    from sdprior.vectors import gt_vectors

    log = AV2Log(AV2_LOG)
    poses = log.pose_set(log.timestamps[::stride][:n])
    return gt_vectors(
        load_hdmap(AV2_LOG), poses.poses, poses.sample_ids, EgoGrid.make((60, 30), 0.15), cities=poses.cities[0]
    )


def as_pred(gt, seed: int = 0):
    """GT as predictions, with seeded random scores."""
    pred = gt.copy()
    pred["score"] = np.random.default_rng(seed).random(len(pred))
    pred.attrs = {**gt.attrs, "sdprior_vectors": {**gt.attrs["sdprior_vectors"], "role": "pred"}}
    return pred
