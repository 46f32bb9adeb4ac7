"""HD ground-truth rasterisation speed on the real Argoverse 2 Pittsburgh log (120 x 60 m at 0.3 m).

Times `sdprior.rasterize_hdmap` on every logged pose of the fixture log (2,637 poses) and on poses
sampled along its lanes every 2 m, in batches of --batch, single thread: semantic masks alone, and with
instance ids and direction masks. Prints the median per-sample time over --repeat runs, and the time
to read the map.
Usage: .venv/bin/python benchmarks/gt.py [--batch 200] [--repeat 5]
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

from sdprior.hdmap import load_hdmap, sample_lane_poses  # noqa: E402
from sdprior.poses.av2 import AV2Log  # noqa: E402
from sdprior.raster import rasterize_hdmap  # noqa: E402

LOG = REPO / "fixtures" / "av2" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def per_sample_ms(hdmap, poses, batch: int, repeat: int, **extras) -> float:
    rasterize_hdmap(hdmap, poses[:batch], **extras)  # builds the map's index once, as training would
    runs = []
    for _ in range(repeat):
        start = time.perf_counter()
        for lo in range(0, len(poses), batch):
            rasterize_hdmap(hdmap, poses[lo : lo + batch], **extras)
        runs.append((time.perf_counter() - start) / len(poses) * 1000)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    start = time.perf_counter()
    hdmap = load_hdmap(LOG)
    read_s = time.perf_counter() - start
    logged = AV2Log(LOG).poses
    lanes = sample_lane_poses(hdmap, spacing_m=2.0, seed=0)
    print(
        f"AV2 log {LOG.name} ({hdmap.city}): map read in {read_s * 1000:.0f} ms; "
        f"{sum(len(v) for v in hdmap.class_lines.values())} GT polylines"
    )
    print(f"{'poses':24} {'n':>6} {'semantic ms/sample':>19} {'+instances+directions':>22}")
    for name, poses in (("logged ego poses", logged), ("lane samples every 2 m", lanes)):
        plain = per_sample_ms(hdmap, poses, args.batch, args.repeat)
        full = per_sample_ms(hdmap, poses, args.batch, args.repeat, instances=True, directions=True)
        print(f"{name:24} {len(poses):6d} {plain:19.3f} {full:22.3f}")


if __name__ == "__main__":
    main()
