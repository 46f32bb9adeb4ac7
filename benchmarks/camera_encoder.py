"""Camera BEV encoder speed: ``reference`` (P-MapNet's camera branch) and ``fast``, eval-mode forwards
under ``torch.no_grad``, whole and by part (image trunk, view MLPs, ground projection).

Setting (issue 18): six cameras (:func:`pmapnet.bench.synthetic_cameras`: a nuScenes-like rig, uint8
noise images) at 128 x 352, 120 x 60 m @ 0.3 m (200 x 400 cells), C = 64, batch 1, ``--threads`` 2;
the median of ``--repeats`` forwards after one warm-up. The variants are timed round-robin, so a changing
machine load slows both alike; the ratios are the figures to compare across machines.

    python benchmarks/camera_encoder.py [--repeats 5] [--threads 2] [--json]

No anchor: P-MapNet's own camera branch cannot be built on a CPU-only machine without torchvision (its
``model/utils/base.py`` imports it, and its ``IPM`` calls ``.cuda()`` in the constructor).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

from pmapnet.bench import synthetic_cameras
from pmapnet.config.model import NUSCENES_CAMERAS
from pmapnet.models.bev.camera import CameraBEV
from sdprior.grid import EgoGrid

RANGE_M = (120.0, 60.0)
RESOLUTION = 0.3
IMAGE_SIZE = (128, 352)
PARTS = ("forward", "trunk", "view", "projection")


def _parts(source: CameraBEV, batch: dict[str, torch.Tensor]) -> dict[str, Callable[[], object]]:
    images, cam_to_ego = batch["images"], batch["cam_to_ego"]
    features = source.features(images)
    views = source.view_fusion(features)
    return {
        "forward": lambda: source(batch),
        "trunk": lambda: source.features(images),
        "view": lambda: source.view_fusion(features),
        "projection": lambda: source.ipm(views, cam_to_ego),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--channels", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    grid = EgoGrid.make(RANGE_M, RESOLUTION)
    batch = synthetic_cameras(1, NUSCENES_CAMERAS, IMAGE_SIZE)
    times: dict[str, dict[str, list[float]]] = {}
    params: dict[str, int] = {}
    with torch.no_grad():
        runs = {}
        for variant in ("reference", "fast"):
            torch.manual_seed(0)
            source = CameraBEV(args.channels, grid, variant, NUSCENES_CAMERAS, IMAGE_SIZE).eval()
            params[variant] = sum(p.numel() for p in source.parameters())
            runs[variant] = _parts(source, batch)
            times[variant] = {part: [] for part in PARTS}
            for fn in runs[variant].values():
                fn()  # warm-up
        for _ in range(args.repeats):
            for variant, parts in runs.items():
                for part, fn in parts.items():
                    start = time.perf_counter()
                    fn()
                    times[variant][part].append((time.perf_counter() - start) * 1000.0)
    setting = {"range_m": list(RANGE_M), "resolution": RESOLUTION, "cameras": len(NUSCENES_CAMERAS),
               "image_size": list(IMAGE_SIZE), "channels": args.channels, "batch": 1,
               "threads": args.threads, "repeats": args.repeats}  # fmt: skip
    result = {
        "setting": setting,
        "variants": {
            v: {"params": params[v], **{f"{p}_ms": statistics.median(times[v][p]) for p in PARTS}} for v in times
        },
    }
    ref, fast = result["variants"]["reference"], result["variants"]["fast"]
    result["fast_speedup"] = {p: ref[f"{p}_ms"] / fast[f"{p}_ms"] for p in PARTS}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for variant, figures in result["variants"].items():
        parts = ", ".join(f"{p} {figures[f'{p}_ms']:.0f} ms" for p in PARTS)
        print(f"{variant:9s} {figures['params']:>12,} parameters: {parts}")
    print("fast speed-up: " + ", ".join(f"{p} x{r:.1f}" for p, r in result["fast_speedup"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
