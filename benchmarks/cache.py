"""Training-cache throughput: build rate with 1 and 2 workers, random-access read rate.

Builds caches of --samples seeded poses along the Boston Seaport roads (SD prior, 120 x 60 m at 0.3 m,
skeleton) with 1 and 2 worker processes, then reads random samples through `CacheDataset`.
Target: random-access read rate >= 20,000 samples/s. Prints medians of --repeat runs.
With --targets, also builds a cache with HD targets (gt, uint16 instances, bit-packed directions) from
the nuScenes fixture's Boston Seaport map for a tenth of the samples (those inside that map) and reads
it back (copies; directions are unpacked).
Usage: .venv/bin/python benchmarks/cache.py [--samples 20000] [--repeat 3] [--reads 200000] [--targets]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from sdprior.cache import CacheConfig, CacheDataset, build_cache  # noqa: E402
from sdprior.osm.extract import extract  # noqa: E402
from sdprior.poses.poseset import PoseSet  # noqa: E402
from sdprior.raster.poses import poses_along_lines  # noqa: E402
from sdprior.store import write_sdmap_store  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--reads", type=int, default=200_000)
    parser.add_argument("--targets", action="store_true", help="also time a cache with every HD target")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        store = tmp / "boston.parquet"
        sdmap = write_sdmap_store(extract("boston-seaport"), store)
        poses = poses_along_lines(sdmap.lines, args.samples, seed=0)
        samples = PoseSet(poses, ["boston-seaport"] * len(poses))
        rates: dict[int, list[float]] = {1: [], 2: []}
        for run in range(args.repeat):
            for workers in rates:
                out = tmp / f"cache-{workers}-{run}"
                start = time.perf_counter()
                build_cache(out, samples, {"boston-seaport": store}, CacheConfig(), workers=workers, progress=False)
                rates[workers].append(args.samples / (time.perf_counter() - start))
        size_mb = sum(p.stat().st_size for p in (tmp / "cache-1-0" / "chunks").iterdir()) / 1e6
        print(f"cache of {args.samples} samples, 120x60 m @ 0.3 m skeleton: {size_mb:.0f} MB")
        for workers, values in rates.items():
            print(f"build, {workers} worker(s): {statistics.median(values):8.0f} samples/s (median of {args.repeat})")
        ds = CacheDataset(tmp / "cache-1-0", copy=False)
        order = np.random.default_rng(0).integers(0, len(ds), args.reads)
        read_rates = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            for i in order:
                item = ds[int(i)]
                item["sd"][0, 0, 0]  # touch the mapped page
            read_rates.append(args.reads / (time.perf_counter() - start))
        copying = CacheDataset(tmp / "cache-1-0")
        copy_rates = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            for i in order[: args.reads // 10]:
                copying[int(i)]["sd"]  # the default: a writable copy of the sample
            copy_rates.append(args.reads / 10 / (time.perf_counter() - start))
        views, copies = statistics.median(read_rates), statistics.median(copy_rates)
        read = min(views, copies)
        print(
            f"random access read: {views:10.0f} samples/s (copy=False views), {copies:10.0f} samples/s (default, copies)"
        )
        print(f"target read >= 20,000 samples/s -> {'PASS' if read >= 20000 else 'FAIL'}")
        if args.targets:
            _targets(tmp, samples, store, args)


def _targets(tmp: Path, samples: PoseSet, store: Path, args: argparse.Namespace) -> None:
    """Build and read rates of a cache with gt, instances and directions (one worker), over the first
    tenth of the samples that lie inside the fixture's HD map."""
    from sdprior.hdmap import load_hdmap

    hdmap = REPO / "fixtures" / "nuscenes" / "maps" / "expansion" / "boston-seaport.json"
    xmin, ymin, xmax, ymax = load_hdmap(hdmap).bounds
    x, y = samples.poses[:, 0], samples.poses[:, 1]
    inside = np.flatnonzero((x > xmin) & (x < xmax) & (y > ymin) & (y < ymax))[: max(1, len(samples) // 10)]
    samples = PoseSet(samples.poses[inside], [samples.cities[i] for i in inside])
    config = CacheConfig.make(instances=True, directions=True)
    build_rates = []
    for run in range(args.repeat):
        out = tmp / f"targets-{run}"
        start = time.perf_counter()
        build_cache(out, samples, {"boston-seaport": store}, config, [hdmap] * len(samples), progress=False)
        build_rates.append(len(samples) / (time.perf_counter() - start))
    size_mb = {
        name: sum(p.stat().st_size for p in (tmp / "targets-0" / "chunks").glob(f"{name}-*.npy")) / 1e6
        for name in ("sd", "gt", "instances", "directions")
    }
    ds = CacheDataset(tmp / "targets-0")
    order = np.random.default_rng(1).integers(0, len(ds), max(1, args.reads // 100))
    read_rates = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        for i in order:
            ds[int(i)]
        read_rates.append(len(order) / (time.perf_counter() - start))
    sizes = ", ".join(f"{name} {mb:.0f} MB" for name, mb in size_mb.items())
    print(f"with HD targets, {len(samples)} samples inside the HD map ({sizes}):")
    print(f"build, 1 worker: {statistics.median(build_rates):8.0f} samples/s (median of {args.repeat})")
    print(f"random access read (copies, directions unpacked): {statistics.median(read_rates):8.0f} samples/s")


if __name__ == "__main__":
    main()
