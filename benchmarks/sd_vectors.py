"""What SD vectors cost (sdprior, torch-free): clipping, tokens, the cache side table.

For seeded poses along the lines of the real Boston Seaport store (fixtures/osm, via ``extract``) and the
Argoverse 2 PIT store (fixtures/av2_sd), at 120 x 60 m @ 0.15 m (P-MapNet's far range), prints:
- ``sd_patch_vectors`` per sample (a batch of --poses poses, the margin-grown patch a cache keeps) beside
  ``rasterize`` of the same poses (skeleton), medians of --repeat runs, wall and process CPU time;
- pieces and tokens per sample (median, 95th percentile, max; 11 points, at most 30 m a token) and how many
  samples a cap of 200 tokens cuts;
- ``sd_tokens`` per sample, and what ``CacheDataset.read_sd_tokens`` does per sample (perturb, re-clip,
  tokenise) from an ``sd_vectors.parquet`` written to a temporary directory;
- bytes per sample of that file, beside the skeleton raster's 1 bit/pixel lower bound.
Usage: .venv/bin/python benchmarks/sd_vectors.py [--poses 400] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from sdprior.cache.sd_vectors import (  # noqa: E402
    DEFAULT_MARGIN_M,
    CacheSDVectors,
    SDVectorIndex,
    TokenSettings,
    write_sd_vectors,
)
from sdprior.grid import PoseNoise, RasterSpec  # noqa: E402
from sdprior.raster import rasterize  # noqa: E402
from sdprior.raster.poses import poses_along_lines  # noqa: E402
from sdprior.store import load_sdmap, write_sdmap_store  # noqa: E402
from sdprior.vectors.sd import sd_patch_vectors, sd_tokens  # noqa: E402


def timed(fn, repeat: int) -> tuple[float, float, object]:
    """Median wall and CPU seconds of ``fn()`` over ``repeat`` runs, and its last result."""
    walls, cpus, result = [], [], None
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), result


def stores(tmp: Path) -> dict[str, Path]:
    from sdprior.osm.extract import extract

    out = {}
    for city, source in (
        ("boston-seaport", REPO / "fixtures" / "osm" / "boston-seaport.osm.pbf"),
        ("PIT", REPO / "fixtures" / "av2_sd" / "PIT.geojson"),
    ):
        out[city] = tmp / f"{city}.parquet"
        write_sdmap_store(extract(city, source), out[city])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=400)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    spec = RasterSpec.make((120.0, 60.0), 0.15, 5)
    grid = spec.grid
    print(
        f"{args.poses} poses per store, 120 x 60 m @ 0.15 m ({grid.height} x {grid.width} px); load {os.getloadavg()[0]:.1f}"
    )
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        for city, path in stores(tmp).items():
            report(city, path, spec, tmp, args.poses, args.repeat)


def report(city: str, path: Path, spec: RasterSpec, tmp: Path, n_poses: int, repeat: int) -> None:
    """The figures of one store."""
    grid = spec.grid
    sdmap = load_sdmap(path)
    poses = poses_along_lines(sdmap.lines, n_poses, seed=0)
    n = len(poses)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rasterize(sdmap, poses[:2], spec=spec)  # the segment index, built once
        w_vec, c_vec, patches = timed(lambda: sd_patch_vectors(sdmap, poses, grid, margin_m=DEFAULT_MARGIN_M), repeat)
        w_ras, c_ras, _ = timed(lambda: rasterize(sdmap, poses, spec=spec), repeat)
    print(f"\n{city}: {len(sdmap)} ways")
    print(
        f"  sd_patch_vectors (margin {DEFAULT_MARGIN_M:g} m): {1e3 * w_vec / n:.3f} ms wall / "
        f"{1e3 * c_vec / n:.3f} ms CPU per sample; rasterize: {1e3 * w_ras / n:.3f} / {1e3 * c_ras / n:.3f} "
        f"(vectors / raster {w_vec / w_ras:.2f}x wall)"
    )
    vectors = CacheSDVectors(patches, DEFAULT_MARGIN_M, TokenSettings())  # type: ignore[arg-type]
    (tmp / city).mkdir()
    file = write_sd_vectors(tmp / city, vectors, "benchmark")
    index = SDVectorIndex(file, n)
    inner = [index.vectors(i, (0.0, 0.0, 0.0), grid) for i in range(n)]
    pieces = np.array([len(p.pieces) for p in inner])
    tokens_all = [sd_tokens(p.pieces, p.attributes, cap=None) for p in inner]
    counts = np.array([len(t.points) for t in tokens_all])
    print(
        f"  pieces per sample: median {np.median(pieces):.0f}, p95 {np.percentile(pieces, 95):.0f}, "
        f"max {pieces.max()}; tokens (30 m, 11 points): median {np.median(counts):.0f}, "
        f"p95 {np.percentile(counts, 95):.0f}, max {counts.max()}; over a cap of 200: "
        f"{int((counts > 200).sum())} of {n} samples"
    )
    w_tok, c_tok, _ = timed(lambda: [sd_tokens(p.pieces, p.attributes) for p in inner], repeat)
    noise = PoseNoise(2.0, 3.0, 1).offsets(np.arange(n))
    w_read, c_read, _ = timed(lambda: [index.tokens_of(index.vectors(i, noise[i], grid)) for i in range(n)], repeat)
    print(
        f"  sd_tokens (cap 200): {1e3 * w_tok / n:.3f} ms wall / {1e3 * c_tok / n:.3f} ms CPU per sample; "
        f"read_sd_tokens with online noise (perturb, re-clip, tokens): {1e3 * w_read / n:.3f} / "
        f"{1e3 * c_read / n:.3f}"
    )
    size = file.stat().st_size
    bits = grid.height * grid.width / 8
    print(
        f"  sd_vectors.parquet: {size:,} bytes, {size / n:,.0f} bytes per sample "
        f"(a 1-bit skeleton raster: {bits:,.0f} bytes per sample; tokens as float32 at cap 200: "
        f"{200 * 11 * 2 * 4 + 200 * 7:,} bytes)"
    )


if __name__ == "__main__":
    main()
