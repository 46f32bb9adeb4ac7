"""pmapnet's LiDAR data loading alone: samples/s of the DataLoader a ``--bev lidar`` run uses.

A cache of the real Argoverse 2 sweep (fixtures/av2_sensor, 100,660 points; ``sdprior cache --av2-root
... --lidar``, 120 x 60 m @ 0.3 m, HD ground truth) is built in a temporary directory; its one sample is
loaded ``--batches`` x ``--batch-size`` times through :class:`pmapnet.data.MapDataset` (points read from
the raw feather file, cropped to the grid, capped at ``--max-points`` by the seeded subsample, SD and GT
rasters from the cache) and :func:`pmapnet.data.collate_batch` (padding + mask), with 0 and ``--workers``
DataLoader workers (spawned, persistent, as training makes them). Prints samples/s per setting (after
one warm-up batch, so worker start-up is not counted) and the points per sample.

    python benchmarks/lidar_loader.py [--batch-size 4] [--batches 20] [--workers 2] [--max-points 81920]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from pmapnet.data import MapDataset, collate_batch  # noqa: E402

AV2_ROOT = REPO / "fixtures" / "av2_sensor"
PIT_GEOJSON = REPO / "fixtures" / "av2_sd" / "PIT.geojson"


def build_cache(root: Path) -> Path:
    """The real AV2 sweep's cache with --lidar at 120 x 60 m @ 0.3 m."""
    from cli.sdprior import main

    store, out = root / "PIT.parquet", root / "cache"
    if main(["extract", "--city", "PIT", "--osm", str(PIT_GEOJSON), "--out", str(store)]) != 0:
        raise SystemExit("lidar_loader: extract failed")
    argv = ["cache", "--sdmap", str(store), "--av2-root", str(AV2_ROOT), "--hdmap", "auto", "--lidar",
            "--range", "120x60", "--res", "0.3", "--out", str(out)]  # fmt: skip
    if main(argv) != 0:
        raise SystemExit("lidar_loader: sdprior cache failed")
    return out


def samples_per_s(dataset: MapDataset, batch_size: int, batches: int, workers: int) -> tuple[float, int]:
    """(samples/s over ``batches`` batches after one warm-up batch, points in the last batch's first sample)."""
    sampler = [[(k, 0)] * batch_size for k in range(batches + 1)]  # (epoch, index): a fresh cap draw per batch
    extra = {"multiprocessing_context": "spawn", "persistent_workers": True} if workers else {}
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=workers, collate_fn=collate_batch, **extra)
    it = iter(loader)
    next(it)  # warm-up: workers started, imports done
    start = time.perf_counter()
    points = 0
    for batch in it:
        points = int(batch["points_mask"][0].sum())
    elapsed = time.perf_counter() - start
    return batches * batch_size / elapsed, points


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-points", type=int, default=81920)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cache = build_cache(Path(tmp))
        for max_points in (args.max_points, 0):
            dataset = MapDataset(cache, points=True, max_points=max_points, points_seed=0)
            for workers in sorted({0, args.workers}):
                rate, n = samples_per_s(dataset, args.batch_size, args.batches, workers)
                cap = f"max_points {max_points}" if max_points else "no cap"
                print(
                    f"{cap:>18s}, {workers} workers, batch {args.batch_size}: {rate:6.1f} samples/s ({n:,} points per sample)"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
