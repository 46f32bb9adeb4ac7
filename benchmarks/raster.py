"""Benchmark: sdprior's SD rasteriser against P-MapNet's SD raster path, on real Boston Seaport OSM data.

Run: ``.venv/bin/python benchmarks/raster.py`` (``--help`` for options). Single thread throughout.

Reports, for 60x30 m @0.15, 120x60 m @0.3 and 240x60 m @0.3 on the same seeded poses (on the roads):
median per-sample time of both implementations (the P-MapNet path as published, with its per-point
resampling loop, and a vectorised variant) and the ratio (target >= 50x at 120x60 m @0.3), the
raster agreement within 1 px both ways (target >= 0.98), the per-sample time on a city of 5x5 tiled
copies of Boston relative to Boston (target <= 1.5x) and, for information, the other channel modes.
Times are CPU time of this (single-threaded) process, ``time.process_time``, so that other load on a
shared machine does not count. Exit status 1 when a target is missed.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pmapnet_baseline import agreement_within_1px, pmapnet_rasterize  # noqa: E402

from sdprior.raster import rasterize  # noqa: E402
from sdprior.raster.poses import poses_along_lines  # noqa: E402
from sdprior.raster.sd import sd_index  # noqa: E402
from sdprior.store import SDMap, load_sdmap  # noqa: E402

CONFIGS = [((120, 60), 0.3), ((60, 30), 0.15), ((240, 60), 0.3)]
MAIN_CONFIG = CONFIGS[0]
TARGET_RATIO, TARGET_AGREEMENT, TARGET_SCALE = 50.0, 0.98, 1.5
REFERENCE_MS = 10.3  # P-MapNet's own code, Boston 120x60 m @0.3, one core of the project's machine kind


def load_boston(workdir: Path) -> SDMap:
    """The default-preset Boston Seaport store (extracted from the embedded OSM PBF), loaded."""
    from sdprior.osm.extract import extract_store

    out = workdir / "boston-seaport.parquet"
    extract_store(city="boston-seaport", out=out)
    return load_sdmap(out)


def tiled(sdmap: SDMap, nx: int = 5, ny: int = 5) -> SDMap:
    """A city of nx × ny copies of ``sdmap``, shifted by its extent (copy (0, 0) is the original)."""
    xmin, ymin, xmax, ymax = sdmap.bounds
    step = np.array([xmax - xmin + 10.0, ymax - ymin + 10.0])
    lines, categories = [], []
    for i in range(nx):
        for j in range(ny):
            shift = step * (i, j)
            lines += [line + shift for line in sdmap.lines]
            categories += list(sdmap.line_category)
    return SDMap.from_lines(lines, categories, city="boston-seaport-x25")


def time_ours(sdmap: SDMap, poses: np.ndarray, range_m, resolution, repeats: int, channels: str = "skeleton") -> float:
    """Median over ``repeats`` of (one batch call's time / batch size), milliseconds per sample."""
    rasterize(sdmap, poses[:2], range_m, resolution, channels=channels)  # index built and cached here
    times = []
    for _ in range(repeats):
        start = time.process_time()
        rasterize(sdmap, poses, range_m, resolution, channels=channels)
        times.append((time.process_time() - start) / len(poses))
    return 1e3 * statistics.median(times)


def time_baseline(lines, poses: np.ndarray, range_m, resolution, resample: str = "loop") -> tuple[float, np.ndarray]:
    """Median per-sample time (ms) of the P-MapNet path, and its rasters."""
    rasters, times = [], []
    for pose in poses:
        start = time.process_time()
        rasters.append(pmapnet_rasterize(lines, pose[None], range_m, resolution, resample=resample))
        times.append(time.process_time() - start)
    return 1e3 * statistics.median(times), np.concatenate(rasters)


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=200, help="number of seeded poses on Boston's roads (200)")
    parser.add_argument("--repeats", type=int, default=9, help="timed repeats of sdprior's batch call (9)")
    parser.add_argument("--seed", type=int, default=0, help="pose seed (0)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)

    with tempfile.TemporaryDirectory() as tmp:
        boston = load_boston(Path(tmp))
    geoms = list(shapely.linestrings(line) for line in boston.lines)
    poses = poses_along_lines(boston.lines, args.poses, seed=args.seed)
    start = time.process_time()
    sd_index(boston)
    build_ms = 1e3 * (time.process_time() - start)
    print(
        f"Boston Seaport: {len(boston.lines)} lines, {len(sd_index(boston))} indexed pieces "
        f"(index built once in {build_ms:.1f} ms); {len(poses)} poses on the roads, seed {args.seed}; "
        f"single thread (cv2 threads = {cv2.getNumThreads()})"
    )
    print()
    print("P-MapNet path: 'as published' resamples with a per-point Python loop (line.interpolate), 'vectorised'")
    print("uses shapely 2's line_interpolate_point (same raster, faster). Times: median ms per sample, CPU time")
    print("of this process (time.process_time), so other load on the machine does not inflate them.")
    print(f"Reference: P-MapNet's own code took {REFERENCE_MS} ms/sample for Boston 120x60 m @0.3 (REFERENCE.md §6).")
    print()
    header = (
        f"{'patch':<16}{'published':>11}{'vectorised':>12}{'sdprior':>10}{'speed-up':>10}{'vs vect.':>10}"
        f"{'ours->base':>12}{'base->ours':>12}"
    )
    print(header)
    print("-" * len(header))
    failures = []
    for range_m, resolution in CONFIGS:
        base_ms, base_rasters = time_baseline(geoms, poses, range_m, resolution, "loop")
        vect_ms, vect_rasters = time_baseline(geoms, poses, range_m, resolution, "vectorised")
        assert np.array_equal(base_rasters, vect_rasters)
        ours_ms = time_ours(boston, poses, range_m, resolution, args.repeats)
        ours = rasterize(boston, poses, range_m, resolution)
        fwd, back = agreement_within_1px(ours, base_rasters)
        ratio = base_ms / ours_ms
        label = f"{range_m[0]}x{range_m[1]} m @{resolution}"
        print(
            f"{label:<16}{base_ms:>11.3f}{vect_ms:>12.3f}{ours_ms:>10.4f}{ratio:>9.1f}x{vect_ms / ours_ms:>9.1f}x"
            f"{fwd:>12.4f}{back:>12.4f}"
        )
        if (range_m, resolution) == MAIN_CONFIG:
            main_ratio, main_ours_ms = ratio, ours_ms
            if ratio < TARGET_RATIO:
                failures.append(f"speed-up {ratio:.1f}x < {TARGET_RATIO:g}x at {label}")
        if min(fwd, back) < TARGET_AGREEMENT:
            failures.append(f"agreement {min(fwd, back):.4f} < {TARGET_AGREEMENT} at {label}")
    print(f"sdprior at 120x60 m @0.3 vs the reference {REFERENCE_MS} ms: {REFERENCE_MS / main_ours_ms:.0f}x")
    print()

    range_m, resolution = MAIN_CONFIG
    big = tiled(boston)
    start = time.process_time()
    sd_index(big)
    big_build_ms = 1e3 * (time.process_time() - start)
    boston_ms = time_ours(boston, poses, range_m, resolution, args.repeats)
    big_ms = time_ours(big, poses, range_m, resolution, args.repeats)
    scale = big_ms / boston_ms
    few = poses[:20]
    base_boston_ms, _ = time_baseline(geoms, few, range_m, resolution, "vectorised")
    base_big_ms, _ = time_baseline(
        list(shapely.linestrings(line) for line in big.lines), few, range_m, resolution, "vectorised"
    )
    print(f"Scale, 120x60 m @0.3: 5x5 tiled Boston ({len(big.lines)} lines, index built in {big_build_ms:.0f} ms)")
    print(f"  sdprior                {boston_ms:.4f} ms/sample on Boston, {big_ms:.4f} on the 25x city: {scale:.2f}x")
    print(
        f"  P-MapNet (vectorised)  {base_boston_ms:.2f} ms/sample on Boston, {base_big_ms:.2f} on the 25x city: "
        f"{base_big_ms / base_boston_ms:.1f}x  (first {len(few)} poses)"
    )
    if scale > TARGET_SCALE:
        failures.append(f"25x city costs {scale:.2f}x > {TARGET_SCALE}x")
    print()

    print("Other channel modes, 120x60 m @0.3 (ms/sample):")
    for channels in ("category", "direction", "distance"):
        print(f"  {channels:<10}{time_ours(boston, poses, range_m, resolution, args.repeats, channels):.4f}")
    print()

    print(
        f"{verdict(main_ratio >= TARGET_RATIO)}: speed-up over the published path >= {TARGET_RATIO:g}x at 120x60 m @0.3"
        f" ({main_ratio:.0f}x)"
    )
    print(
        f"{verdict(not any('agreement' in f for f in failures))}: agreement within 1 px >= {TARGET_AGREEMENT} both ways, all patches"
    )
    print(f"{verdict(scale <= TARGET_SCALE)}: 25x city per-sample time <= {TARGET_SCALE}x Boston's ({scale:.2f}x)")
    for failure in failures:
        print(f"  missed: {failure}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
