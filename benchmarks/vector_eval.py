"""Vector AP throughput of ``sdprior eval-vectors`` (maptr, pmapnet, pmapnet-fixed) at 60 x 30 m.

Ground truth: ``sdprior gt --vectors`` of real poses (the Argoverse 2 fixture log, every ``--stride``-th
pose; 60 x 30 m patch), keeping the samples with at least ``--min-elements`` elements. The log's samples hold
17-24 elements (21 on average); ``--elements N`` brings each sample up to N by laying a second real patch
over it: a seeded choice of the rows of the sample half the log's list away, in their own ego frame (their
order kept, after the sample's own rows). Predictions, seeded:
every GT element with Gaussian noise of 0.3 m on its vertices, a fifth moved 2 m sideways, a tenth
dropped, plus one false positive per sample for each 10 elements, scores uniform. Times
:func:`sdprior.metrics.vector_eval.evaluate_vectors` only (the files are read before), ``--repeats`` times
on chunks of ``--chunk`` samples, and prints samples/s (median over chunks, and overall) with the ratio to
the 200 samples/s target. CPU time of the process is printed too, which a loaded machine distorts less.
One core: OpenCV runs single-threaded (``cv2.setNumThreads(1)``), as numpy does (``OMP_NUM_THREADS=1``).

``--reference`` also times the P-MapNet protocols' implementation from before issue 17's speed-up
(``tests/vector_eval_pmapnet_reference.py``) on the same chunks, interleaved run by run with the current one,
checks that both give the same result dict digit for digit on every chunk, and prints the speed-up.

Usage: .venv/bin/python benchmarks/vector_eval.py [--stride 10] [--min-elements 0] [--elements 30] [--chunk 100]
       [--seed 0] [--repeats 3] [--protocols maptr,pmapnet,pmapnet-fixed] [--reference] [--workers 1]

--workers N passes evaluate_vectors(workers=N) (worker processes; their start, ~1 s, counts in the wall time,
so give them big chunks, e.g. --stride 1 --chunk 2000): samples/s are then wall-clock figures only.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import shapely  # noqa: E402

TARGET = 200.0
AV2_LOG = REPO / "fixtures" / "av2" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


def ground_truth(stride: int, min_elements: int):
    from sdprior.grid import EgoGrid
    from sdprior.hdmap import load_hdmap
    from sdprior.poses.av2 import AV2Log
    from sdprior.vectors import gt_vectors

    log = AV2Log(AV2_LOG)
    poses = log.pose_set(log.timestamps[::stride])
    gt = gt_vectors(load_hdmap(AV2_LOG), poses.poses, poses.sample_ids, EgoGrid.make((60, 30), 0.15), cities="PIT")
    sizes = gt.groupby("sample_id").size()
    keep = set(sizes[sizes >= min_elements].index)
    gt = gt[gt["sample_id"].isin(keep)].reset_index(drop=True)
    gt.attrs["sdprior_vectors"] = {
        **gt.attrs["sdprior_vectors"],
        "sample_ids": [s for s in gt.attrs["sdprior_vectors"]["sample_ids"] if s in keep],
    }
    return gt


def pad_elements(gt, elements: int, seed: int):
    """GT with each sample brought up to ``elements`` rows (see the module docstring); unchanged at 0."""
    import pandas as pd

    ids = gt.attrs["sdprior_vectors"]["sample_ids"]
    if elements <= 0 or not ids:
        return gt
    rng = np.random.default_rng(seed)
    rows = {s: part for s, part in gt.groupby("sample_id", sort=False)}
    parts = []
    for k, sample in enumerate(ids):
        own = rows[sample]
        other = rows[ids[(k + len(ids) // 2) % len(ids)]]
        need = min(max(elements - len(own), 0), len(other))
        pick = np.sort(rng.choice(len(other), need, replace=False))
        parts += [own, other.iloc[pick].assign(sample_id=sample)]
    out = pd.concat(parts, ignore_index=True)
    out.attrs = gt.attrs
    return out


def predictions(gt, seed: int):
    rng = np.random.default_rng(seed)
    pred = gt.drop(columns=["geometry_city"]).copy()
    moved = rng.random(len(pred)) < 0.2
    shift = np.where(moved, 2.0, 0.0)

    def jitter(xy: np.ndarray) -> np.ndarray:
        return xy + rng.normal(0, 0.3, xy.shape)

    geoms = shapely.transform(pred.geometry.array, jitter)
    geoms = np.where(moved, shapely.transform(geoms, lambda xy: xy + [0.0, 2.0]), geoms)
    pred["geometry"] = geoms
    pred["score"] = rng.random(len(pred))
    pred = pred[rng.random(len(pred)) >= 0.1]
    extra = []
    for sample, count in gt.groupby("sample_id").size().items():
        for _ in range(max(1, count // 10)):
            x0, y0 = rng.uniform(-30, 20), rng.uniform(-15, 15)
            extra.append((sample, str(rng.choice(["divider", "ped_crossing", "boundary"])), x0, y0))
    import geopandas as gpd
    import pandas as pd

    fp = gpd.GeoDataFrame(
        {
            "sample_id": [e[0] for e in extra],
            "class": [e[1] for e in extra],
            "score": rng.random(len(extra)),
        },
        geometry=[shapely.linestrings([[e[2], e[3]], [e[2] + 10, e[3] + rng.normal(0, 1)]]) for e in extra],
    )
    out = gpd.GeoDataFrame(pd.concat([pred.drop(columns=["city"]), fp], ignore_index=True), geometry="geometry")
    out.attrs["sdprior_vectors"] = {**gt.attrs["sdprior_vectors"], "role": "pred"}
    return out, shift


def chunks(frame, ids, size):
    for k in range(0, len(ids), size):
        part = ids[k : k + size]
        sub = frame[frame["sample_id"].isin(set(part))]
        sub.attrs["sdprior_vectors"] = {**frame.attrs["sdprior_vectors"], "sample_ids": part}
        yield sub


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stride", type=int, default=10)
    parser.add_argument("--min-elements", type=int, default=0, help="keep samples with at least this many elements")
    parser.add_argument("--elements", type=int, default=0, help="pad each sample to this many GT elements (0: no)")
    parser.add_argument("--chunk", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--protocols", default="maptr,pmapnet,pmapnet-fixed")
    parser.add_argument("--repeats", type=int, default=1, help="runs over the chunks (the median is over all)")
    parser.add_argument("--reference", action="store_true", help="compare the P-MapNet protocols with the old code")
    parser.add_argument(
        "--workers", type=int, default=1, help="evaluate_vectors(workers=N): worker processes (wall time counts)"
    )
    args = parser.parse_args()

    import cv2

    cv2.setNumThreads(1)
    from sdprior.metrics.vector_eval import evaluate_vectors

    gt = pad_elements(ground_truth(args.stride, args.min_elements), args.elements, args.seed)
    pred, _ = predictions(gt, args.seed)
    ids = gt.attrs["sdprior_vectors"]["sample_ids"]
    print(
        f"{len(ids)} samples (Argoverse 2 fixture log, 60 x 30 m): {len(gt) / len(ids):.1f} GT and "
        f"{len(pred) / len(ids):.1f} predicted elements per sample"
    )
    pairs = list(zip(chunks(pred, ids, args.chunk), chunks(gt, ids, args.chunk)))
    for protocol in args.protocols.split(","):
        runs = {"current": functools.partial(evaluate_vectors, workers=args.workers)}
        if args.reference and protocol != "maptr":
            runs["reference"] = _reference(protocol)
        stats: dict[str, dict[str, list[float]]] = {name: {"rates": [], "wall": [], "cpu": []} for name in runs}
        maps, same = [], True
        for _ in range(args.repeats):
            for p, g in pairs:
                n = len(g.attrs["sdprior_vectors"]["sample_ids"])
                results = {}
                for name, run in runs.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        results[name] = run(p, g, protocol)
                    dt, dc = time.perf_counter() - t0, time.process_time() - c0
                    stats[name]["rates"].append(n / dt)
                    stats[name]["wall"].append(dt)
                    stats[name]["cpu"].append(dc)
                maps.append(results["current"]["map"])
                same &= all(r == results["current"] for r in results.values())
        for name in runs:
            st = stats[name]
            median = statistics.median(st["rates"])
            total = len(ids) * args.repeats
            label = protocol if name == "current" else "  (reference)"
            # the workers' CPU time is not this process's: with workers, per CPU second means nothing
            per_cpu = f"; {total / sum(st['cpu']):.1f} per CPU second" if args.workers == 1 or name != "current" else ""
            print(
                f"{label:14} {median:7.1f} samples/s median of {len(st['rates'])} chunks "
                f"({total / sum(st['wall']):.1f} overall{per_cpu}), "
                f"{median / TARGET:.2f}x the {TARGET:.0f}/s target"
                + (f"; mAP of the chunks {min(maps):.3f}-{max(maps):.3f}" if name == "current" else "")
            )
        if "reference" in runs:
            ratio = sum(stats["reference"]["cpu"]) / sum(stats["current"]["cpu"])
            print(f"{'':14} speed-up {ratio:.2f}x (CPU time); results identical on every chunk: {same}")
            if not same:
                raise SystemExit(f"{protocol}: the current code's results differ from the reference's")


def _reference(protocol: str):
    """evaluate_vectors with the P-MapNet protocols' implementation from before issue 17."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "vector_eval_pmapnet_reference", REPO / "tests" / "vector_eval_pmapnet_reference.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    import sdprior.metrics.vector_eval.pmapnet as current

    def run(pred, gt, protocol):
        from sdprior.metrics.vector_eval import evaluate_vectors

        saved = current.evaluate_pmapnet, current.FAITHFUL, current.FIXED
        current.evaluate_pmapnet, current.FAITHFUL, current.FIXED = (
            module.evaluate_pmapnet,
            module.FAITHFUL,
            module.FIXED,
        )
        try:
            return evaluate_vectors(pred, gt, protocol)
        finally:
            current.evaluate_pmapnet, current.FAITHFUL, current.FIXED = saved

    return run


if __name__ == "__main__":
    main()
