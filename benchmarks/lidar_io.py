"""LiDAR reading speed and the size of a cache's LiDAR recipes (``sdprior cache --lidar``).

Prints, as medians of --repeat runs:
- ``read_recipe`` of the real Argoverse 2 sweep (fixtures/av2_sensor, 100,660 points, one feather file);
- ``read_recipe`` of a nuScenes-sized sample: 3 ``.pcd.bin`` sweeps of 34,720 points each (the HDL-32E's
  typical count) with non-identity transforms, written to a temporary directory;
- the loader alone: ``CacheDataset`` samples/s reading points (``ds[i]`` with arrays=["points"]) from a cache
  of the real AV2 log built with --lidar;
- ``lidar.parquet`` bytes per sample for a nuScenes v1.0-trainval-sized cache (34,149 samples x 3 sweeps,
  nuScenes-style file names), how long it takes to open, and what storing the points instead would take.
Usage: .venv/bin/python benchmarks/lidar_io.py [--repeat 20]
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

from sdprior.cache.lidar import CacheLidar, LidarIndex, write_lidar  # noqa: E402
from sdprior.sensors import LidarRecipe, av2_recipe, read_recipe  # noqa: E402
from sdprior.sensors.se3 import se3_from_quaternion  # noqa: E402

AV2_ROOT = REPO / "fixtures" / "av2_sensor"
AV2_LOG = AV2_ROOT / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
AV2_SWEEP_NS = 315973157959879000
PIT_GEOJSON = REPO / "fixtures" / "av2_sd" / "PIT.geojson"
NUSC_POINTS_PER_SWEEP = 34_720
TRAINVAL_SAMPLES = 34_149


def median_ms(fn, repeat: int) -> float:
    fn()  # warm: imports, page cache
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def random_transforms(rng: np.random.Generator, n: int) -> np.ndarray:
    yaw = rng.uniform(-np.pi, np.pi, n)
    q = np.stack([np.cos(yaw / 2), 0.01 * rng.standard_normal(n), 0.01 * rng.standard_normal(n), np.sin(yaw / 2)], 1)
    return se3_from_quaternion(q, rng.uniform(-5, 5, (n, 3)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20, help="timed runs (median reported)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)

    recipe = av2_recipe(AV2_LOG, AV2_SWEEP_NS)
    ms = median_ms(lambda: read_recipe(recipe, AV2_LOG), args.repeat)
    print(f"AV2 feather sweep (100,660 points) read_recipe: {ms:.1f} ms median (target <= 20 ms)")

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        files = []
        for k in range(3):
            pts = np.column_stack(
                [rng.uniform(-60, 60, (NUSC_POINTS_PER_SWEEP, 3)), rng.uniform(0, 255, NUSC_POINTS_PER_SWEEP),
                 rng.integers(0, 32, NUSC_POINTS_PER_SWEEP)]
            ).astype("<f4")  # fmt: skip
            name = f"sweeps/LIDAR_TOP/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__15324029276{k:05d}.pcd.bin"
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            pts.tofile(root / name)
            files.append(name)
        nusc = LidarRecipe(tuple(files), random_transforms(rng, 3), [0.0, 0.05, 0.1], 2.2, "nuscenes")
        ms = median_ms(lambda: read_recipe(nusc, root), args.repeat)
        print(f"nuScenes-sized sample (3 x {NUSC_POINTS_PER_SWEEP:,} points) read_recipe: {ms:.1f} ms median")

        # the loader alone, on a real cache of the AV2 log
        from sdprior import CacheDataset
        from sdprior.cache import build_cache, select_samples
        from sdprior.cache.lidar import lidar_recipes
        from sdprior.osm.extract import extract_store

        store = root / "PIT.parquet"
        extract_store(city="PIT", osm=PIT_GEOJSON, out=store)
        selected = select_samples(av2_root=AV2_ROOT)
        build_cache(root / "cache", selected, {"PIT": store}, progress=False)
        from sdprior.cache import read_manifest

        write_lidar(
            root / "cache", lidar_recipes(selected, progress=False), read_manifest(root / "cache")["samples_sha256"]
        )
        ds = CacheDataset(root / "cache", arrays=["points"])
        n = max(args.repeat, 10)
        t0 = time.perf_counter()
        for _ in range(n):
            ds[0]
        rate = n / (time.perf_counter() - t0)
        print(f"CacheDataset points loader alone (1 process): {rate:.0f} samples/s (AV2, 100,660 points each)")

        # recipes of a trainval-sized cache
        recipes = []
        for i in range(TRAINVAL_SAMPLES):
            stamp = 1532402927647951 + 500_000 * i
            names = tuple(
                f"{'samples' if k == 0 else 'sweeps'}/LIDAR_TOP/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__"
                f"{stamp - 50_000 * k}.pcd.bin"
                for k in range(3)
            )
            recipes.append(LidarRecipe(names, random_transforms(rng, 3), [0.0, 0.05, 0.1], 2.2, "nuscenes"))
        lidar = CacheLidar(root, "nuscenes", 3, 2.2, recipes)
        path = write_lidar(root, lidar, "0" * 64)
        size = path.stat().st_size
        t0 = time.perf_counter()
        index = LidarIndex(path, TRAINVAL_SAMPLES)
        open_s = time.perf_counter() - t0
        assert index.recipe(123) == recipes[123]
        stored = TRAINVAL_SAMPLES * 3 * NUSC_POINTS_PER_SWEEP * 5 * 4
        print(
            f"lidar.parquet for {TRAINVAL_SAMPLES:,} samples x 3 sweeps: {size / 1e6:.1f} MB = {size / TRAINVAL_SAMPLES:.0f} "
            f"bytes/sample (opened in {open_s:.2f} s); storing the points instead: {stored / 1e9:.0f} GB "
            f"({stored / size:,.0f}x)"
        )


if __name__ == "__main__":
    main()
