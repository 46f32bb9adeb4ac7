"""What the SD polyline tokens cost: the post-BEV forward of the fast variant with ``model.sd_input`` raster,
tokens and both, at 120 x 60 m @ 0.3 m with 200 tokens (sdprior's default cap), timed round-robin so that
a loaded machine slows every input alike. Prints per input the median forward (ms) and its ratio to the
raster one; the target (issue 19) is tokens / both within +10 % of raster.

The models and inputs are what ``pmapnet bench --variant fast --sd-input MODE --tokens 200`` times
(:func:`pmapnet.bench.synthetic_batch` / :func:`~pmapnet.bench.synthetic_tokens`), eval mode, no autograd.

Usage: .venv/bin/python benchmarks/sd_tokens.py [--config reference-fast|cpu-small] [--rounds 7] [--tokens 200]
[--threads 2] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import torch

from pmapnet.bench import synthetic_batch, synthetic_tokens
from pmapnet.config import CPU_SMALL, ModelConfig
from pmapnet.models import build_model
from pmapnet.models.sd_tokens import token_vocab_sizes
from sdprior.grid import EgoGrid

CONFIGS = {"reference-fast": ModelConfig(variant="fast"), "cpu-small": CPU_SMALL}
MODES = ("raster", "tokens", "both")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=tuple(CONFIGS), default="reference-fast")
    parser.add_argument("--rounds", type=int, default=7, help="timed forwards per input (median; default 7)")
    parser.add_argument("--tokens", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    grid = EgoGrid(120.0, 60.0, 0.3)
    base = replace(CONFIGS[args.config], fusion="cross-attn", bev_source="cached")
    data = synthetic_batch(1, grid, base.sd_channels, dev, base.n_direction)
    bev = torch.randn(1, base.bev_channels, *grid.shape, generator=torch.Generator().manual_seed(0)).to(dev)
    tokens = synthetic_tokens(1, args.tokens, grid, token_vocab_sizes(), dev)
    models = {}
    for mode in MODES:
        torch.manual_seed(0)
        models[mode] = build_model(replace(base, sd_input=mode), grid).to(dev).eval()
    times: dict[str, list[float]] = {m: [] for m in MODES}

    def forward(mode: str) -> None:
        model = models[mode]
        model.forward_post_bev(bev, data["sd"] if mode != "tokens" else None, tokens if mode != "raster" else None)

    with torch.no_grad():
        for mode in MODES:  # warm-up
            forward(mode)
        for _ in range(args.rounds):
            for mode in MODES:
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                start = time.perf_counter()
                forward(mode)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                times[mode].append(1000 * (time.perf_counter() - start))
    raster = statistics.median(times["raster"])
    print(
        f"{args.config} (fast variant, C = {base.bev_channels}), 120x60 m @ 0.3 m, batch 1, {args.tokens} tokens, "
        f"{args.device}, {args.threads} threads, {args.rounds} round-robin rounds:"
    )
    for mode in MODES:
        med = statistics.median(times[mode])
        params = sum(p.numel() for p in models[mode].post_bev.parameters())
        print(
            f"  {mode:7s} forward median {med:8.1f} ms (min {min(times[mode]):.1f})  x{med / raster:.3f} of raster  "
            f"{params:,} parameters"
        )


if __name__ == "__main__":
    main()
