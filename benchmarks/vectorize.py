"""Post-processing time per sample (pmapnet.vectorize): the three heads of a 200 x 400 sample -> vector elements.

Heads are oracle heads (pmapnet.vectorize.oracle) of the real nuScenes fixture (Boston Seaport, 70 samples)
at P-MapNet's 60 x 30 m setting (0.15 m: 200 x 400 px), with the embedding spread a trained model's
discriminative loss allows (0.125 per dimension); the cache is built into a temporary directory. Prints the
median / p90 / max milliseconds per sample (wall and process CPU time) on ONE core (OpenCV, BLAS and torch limited to one thread), the
median per stage, the elements per sample, and the MapTR / P-MapNet vector AP (per class and threshold) of the
oracle elements (what the post-processing alone loses) against the ground truth of `sdprior gt --vectors`: the
HD map's own polylines cut to the patch (a cut outline's parts rejoined where its first vertex split them, as
MapTR's and P-MapNet's GT code does).
--png PATH also draws sample --png-sample (docs/vectors.png): the GT raster dimmed, the GT vectors (the HD map's
polylines) in white, the oracle elements in their class colours.
Usage: .venv/bin/python benchmarks/vectorize.py [--samples N] [--repeat 3] [--png docs/vectors.png]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


def main() -> None:
    import cv2

    from cli.sdprior import main as sdprior_main
    from pmapnet.vectorize import pipeline, vectorize_heads
    from pmapnet.vectorize.oracle import oracle_heads
    from pmapnet.vectors import cache_gt_vectors
    from sdprior.cache import CacheDataset
    from sdprior.metrics.vector_eval import evaluate_vectors
    from sdprior.vectors import vectors_frame

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=70, help="samples timed (of the 70)")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per sample (the minimum counts)")
    parser.add_argument("--png", help="write a picture of one sample's vectors over its GT here")
    parser.add_argument("--png-sample", type=int, default=45, help="the sample drawn (cache index)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SDPRIOR_DATA_DIR"] = str(Path(tmp) / "data")
        out = Path(tmp) / "nuscenes60"
        argv = ["cache", "--city", "boston-seaport", "--dataroot", str(REPO / "fixtures" / "nuscenes"), "--hdmap",
                "auto", "--instances", "--directions", "--range", "60x30", "--res", "0.15", "--out", str(out)]  # fmt: skip
        assert sdprior_main(argv) == 0
        ds = CacheDataset(out)
        grid = ds.config.spec.grid
        stages = {name: 0.0 for name in ("find_instances", "centre_pixels", "trace", "_extended", "join_pieces")}
        for name in stages:  # time each stage through the pipeline module's own references
            original = getattr(pipeline, name)

            def timed(*a, _f=original, _n=name, **kw):  # type: ignore[no-untyped-def]
                start = time.perf_counter()
                try:
                    return _f(*a, **kw)
                finally:
                    stages[_n] += time.perf_counter() - start

            setattr(pipeline, name, timed)
        times, cpu, counts, pred = [], [], [], {}
        n = min(args.samples, len(ds))
        for i in range(n):
            s = ds[i]
            heads = oracle_heads(s["gt"], s["instances"], s["directions"], spread=0.125, seed=i)
            best, best_cpu = float("inf"), float("inf")
            for _ in range(max(1, args.repeat)):
                start, start_cpu = time.perf_counter(), time.process_time()
                elements = vectorize_heads(*heads, grid)
                best = min(best, time.perf_counter() - start)
                best_cpu = min(best_cpu, time.process_time() - start_cpu)
            times.append(1000 * best)
            cpu.append(1000 * best_cpu)
            counts.append(len(elements))
            pred[ds.sample_ids[i]] = [(e.cls, e.points, e.score) for e in elements]
        gt = cache_gt_vectors(ds, grid)
        gt = gt[gt["sample_id"].isin(pred)]
        gt.attrs = {k: dict(v, sample_ids=list(pred)) if isinstance(v, dict) and "sample_ids" in v else v
                    for k, v in gt.attrs.items()}  # fmt: skip
        frame = vectors_frame(pred, role="pred")
        scores = {
            ("gt", p): evaluate_vectors(frame, gt, protocol=p, range_m=grid.range_m) for p in ("maptr", "pmapnet")
        }
        if args.png:
            picture(args.png, ds, grid, gt, pred, min(args.png_sample, n - 1))
    runs = n * max(1, args.repeat)
    print(f"{n} samples of {grid.height} x {grid.width} px, one thread; the best of {args.repeat} runs each")
    print(
        f"post-processing ms/sample: median {statistics.median(times):.1f}, p90 {np.percentile(times, 90):.1f}, "
        f"max {max(times):.1f}  (target: well under 50)"
    )
    print(
        f"  process CPU time, ms/sample (what one core spends, less sensitive to a loaded machine): median "
        f"{statistics.median(cpu):.1f}, p90 {np.percentile(cpu, 90):.1f}, max {max(cpu):.1f}"
    )
    print(
        "per stage, ms/sample (mean of all runs): " + ", ".join(f"{k} {1000 * v / runs:.1f}" for k, v in stages.items())
    )
    print(f"elements per sample: median {statistics.median(counts):.0f} (GT rows: {len(gt) / n:.1f} per sample)")
    print(f"oracle vector AP against sdprior's GT, the HD map's polylines cut to the patch ({len(gt)} GT rows):")
    for which in ("gt",):
        for p in ("maptr", "pmapnet"):
            r = scores[which, p]
            per_class = "; ".join(
                f"{c} " + "/".join(f"{r['ap'][c][t]:.3f}" for t in ("0.5", "1.0", "1.5")) for c in r["ap"]
            )
            print(f"  {p:8s} mAP {r['map']:.3f}  ({per_class}; AP at 0.5/1.0/1.5 m)")


def picture(path: str, ds, grid, gt, pred, index: int) -> None:  # type: ignore[no-untyped-def]
    """The GT raster (class colours, dimmed), GT vectors in white, the oracle elements in class colours."""
    import cv2

    from pmapnet.vectors import draw_elements
    from sdprior.raster.colours import GT_LINE_BGR, TEXT_BGR
    from sdprior.raster.png import render_sample

    scale = 3
    sid = ds.sample_ids[index]
    s = ds[index]
    tile = render_sample((s["gt"] > 0).astype(np.uint8), None, scale)
    height = grid.height * scale
    base = (tile.astype(np.float32) * 0.45).astype(np.uint8)
    for geom in gt[gt["sample_id"] == sid].geometry:
        px = grid.ego_to_pixel(np.asarray(geom.coords)) * scale
        pts = np.round(np.column_stack([px[:, 0], height - px[:, 1]])).astype(np.int32)
        cv2.polylines(base, [pts], False, GT_LINE_BGR, 3, cv2.LINE_AA)
    image = draw_elements(base, pred[sid], grid, scale, dim=1.0)
    strip = np.full((28, image.shape[1], 3), 20, np.uint8)
    text = f"nuScenes fixture #{index}, 60x30 m @ 0.15 m: GT vectors (white) vs vectors of ORACLE heads (GT as output)"
    cv2.putText(strip, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT_BGR, 1, cv2.LINE_AA)
    cv2.imwrite(path, np.concatenate([strip, image], axis=0))


if __name__ == "__main__":
    main()
