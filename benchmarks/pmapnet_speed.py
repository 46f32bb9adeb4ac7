"""Post-BEV forward speed of the pmapnet model: reference (P-MapNet's structure) vs fast, per fusion mode.

For each fusion mode the two variants are built in the same process and timed ALTERNATELY (reference,
fast, reference, fast...) on the same random inputs (BEV (B, C, H, W) normal, SD raster sparse 0/1), in
eval mode under ``torch.no_grad``, after warm-up: machines shared with other work are noisy, and
alternating exposes both variants to the same noise. Prints per mode the median ms per forward of each,
the minimum (closest to an idle machine), the reference / fast ratio of the medians and the post-BEV
parameter counts. ``--train`` adds :func:`pmapnet.bench.bench` per variant (training-step time and
peak memory; slow at C = 192).

P-MapNet's own post-BEV SD path at C = 192, 120 x 60 m @0.3 m, batch 1, 2 threads takes about 2.2 s a
forward on this machine kind (MODEL_REFERENCE.md); the reference variant is the same structure.

Usage: .venv/bin/python benchmarks/pmapnet_speed.py [--range 120x60] [--res 0.3] [--bev-channels 192]
       [--batch-size 1] [--threads 2] [--repeats 20] [--fusion all|MODE] [--train] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from pmapnet.bench import bench  # noqa: E402
from pmapnet.config import FUSION_MODES, ModelConfig  # noqa: E402
from pmapnet.models import build_model  # noqa: E402
from sdprior.grid import EgoGrid  # noqa: E402


def compare(cfg: ModelConfig, grid: EgoGrid, batch_size: int, repeats: int, warmup: int) -> dict:
    """Alternating forward timings of the reference and fast variants of ``cfg`` (ms)."""
    models = {v: build_model(cfg.replace(variant=v, bev_source="cached"), grid).eval() for v in ("reference", "fast")}
    gen = torch.Generator().manual_seed(0)
    bev = torch.randn(batch_size, cfg.bev_channels, *grid.shape, generator=gen)
    sd = (torch.rand(batch_size, cfg.sd_channels, *grid.shape, generator=gen) > 0.95).float() if cfg.uses_sd else None
    times: dict[str, list[float]] = {v: [] for v in models}
    with torch.no_grad():
        for _ in range(warmup):
            for model in models.values():
                model.forward_post_bev(bev, sd)
        for _ in range(repeats):
            for v, model in models.items():
                start = time.perf_counter()
                model.forward_post_bev(bev, sd)
                times[v].append((time.perf_counter() - start) * 1000.0)
    med = {v: statistics.median(t) for v, t in times.items()}
    return {
        "fusion": cfg.fusion,
        "reference_ms": round(med["reference"], 1),
        "fast_ms": round(med["fast"], 1),
        "reference_min_ms": round(min(times["reference"]), 1),
        "fast_min_ms": round(min(times["fast"]), 1),
        "ratio": round(med["reference"] / med["fast"], 2),
        "reference_params": models["reference"].post_bev_parameters(),
        "fast_params": models["fast"].post_bev_parameters(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--range", default="120x60", help="forward x lateral metres, e.g. 120x60")
    parser.add_argument("--res", type=float, default=0.3)
    parser.add_argument("--bev-channels", type=int, default=192)
    parser.add_argument("--sd-channels", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--fusion", default="all", choices=("all", *FUSION_MODES))
    parser.add_argument("--train", action="store_true", help="also time training steps (pmapnet.bench.bench)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    grid = EgoGrid.make(tuple(float(v) for v in args.range.lower().split("x")), args.res)
    base = ModelConfig(bev_channels=args.bev_channels, sd_channels=args.sd_channels)
    rows = []
    for fusion in FUSION_MODES if args.fusion == "all" else (args.fusion,):
        cfg = base.replace(fusion=fusion)
        row = compare(cfg, grid, args.batch_size, args.repeats, args.warmup)
        if args.train:
            for variant in ("reference", "fast"):
                result = bench(cfg.replace(variant=variant), grid, args.batch_size, threads=args.threads, repeats=3)
                row[f"{variant}_train_step_ms"] = round(result["train_step_ms"], 1)
                row[f"{variant}_peak_mem_mb"] = result["peak_mem_mb"]
        rows.append(row)
        if not args.json:
            print(
                f"{fusion:11s} reference {row['reference_ms']:8.1f} ms (min {row['reference_min_ms']:.1f})  "
                f"fast {row['fast_ms']:7.1f} ms (min {row['fast_min_ms']:.1f})  ratio {row['ratio']:.2f}  "
                f"params {row['reference_params']:,} / {row['fast_params']:,}"
                + (
                    f"  train step {row['reference_train_step_ms']:.0f} / {row['fast_train_step_ms']:.0f} ms"
                    if args.train
                    else ""
                ),
                flush=True,
            )
    setup = {
        "range_m": list(grid.range_m),
        "resolution": grid.resolution,
        "shape": list(grid.shape),
        "bev_channels": args.bev_channels,
        "batch_size": args.batch_size,
        "threads": args.threads,
        "repeats": args.repeats,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "torch": torch.__version__,
    }
    if args.json:
        print(json.dumps({"setup": setup, "results": rows}, indent=2))
    else:
        print(
            f"(median of {args.repeats} alternating runs, batch {args.batch_size}, {args.threads} threads, "
            f"{grid.range_x:g}x{grid.range_y:g} m @{grid.resolution:g} m = {grid.shape[0]}x{grid.shape[1]} px, "
            f"1-min load average {setup['load_average_1min']})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
