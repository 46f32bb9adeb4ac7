"""Speed of the post-BEV model (what ``pmapnet bench`` prints): forward time, training-step time, peak memory.

:func:`bench` times ``PMapNet.forward_post_bev`` on random inputs (BEV (B, C, H, W) normal, SD raster a
sparse 0/1 pattern): the median of ``repeats`` runs after ``warmup`` runs, in eval mode under
``torch.no_grad``; then the median of ``train_repeats`` training steps (forward + :class:`PMapNetLoss` on a
synthetic GT with instances and directions + backward + Adam step over the post-BEV parameters).

Peak memory (``peak_mem_mb``, with ``peak_mem_kind`` saying which): on CUDA
``torch.cuda.max_memory_allocated`` over the training steps (model, optimizer state, activations and
gradients; the allocator's cache is not counted); on the CPU the peak resident set size sampled every
millisecond from ``/proc/self/statm`` during the training steps minus the resident size before the model
was built (so model, inputs, optimizer state and activations; memory the allocator had already cached
before the call is not seen again, so a repeated call in one process can report less). Where
``/proc`` is missing the CPU figure is the growth of ``ru_maxrss`` (a lower bound).
"""

from __future__ import annotations

import os
import resource
import statistics
import threading
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from sdprior.grid import EgoGrid

from .losses import LossConfig, PMapNetLoss
from .models import ModelConfig, build_model

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return None


class _RssSampler:
    """Peak resident set size (bytes) while the ``with`` block runs, sampled every ``period_s``."""

    def __init__(self, period_s: float = 0.001) -> None:
        self.period_s = period_s
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            rss = _rss_bytes()
            if rss is not None:
                self.peak = max(self.peak, rss)
            time.sleep(self.period_s)

    def __enter__(self) -> _RssSampler:
        self.peak = _rss_bytes() or 0
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes() or 0)


def synthetic_batch(
    batch_size: int, grid: EgoGrid, sd_channels: int, device: torch.device, n_direction: int = 37
) -> dict[str, Tensor]:
    """A deterministic batch: lines along x every 10 m (class by row band), instances, directions, SD."""
    h, w = grid.shape
    rows = torch.arange(h, device=device)
    lit = (rows % max(1, round(10 / grid.resolution))) < 5  # 5-px lines, one every 10 m
    band = (rows * 3) // h  # class by lateral band
    gt = torch.zeros(batch_size, 3, h, w, device=device)
    for c in range(3):
        gt[:, c] = (lit & (band == c)).to(torch.float32)[:, None]
    line_id = torch.cumsum((lit & ~torch.roll(lit, 1)).to(torch.int64), 0) * lit
    instances = gt.to(torch.int64) * line_id[None, None, :, None]
    directions = torch.zeros(batch_size, n_direction, h, w, device=device)
    any_line = gt.amax(dim=1)
    directions[:, 0] = 1 - any_line
    directions[:, 1] = any_line
    directions[:, 1 + (n_direction - 1) // 2] = any_line
    gen = torch.Generator(device="cpu").manual_seed(0)
    sd = (torch.rand(batch_size, sd_channels, h, w, generator=gen) > 0.95).to(torch.float32).to(device)
    return {"gt": gt, "instances": instances, "directions": directions, "sd": sd}


def _timed(fn: Callable[[], object], repeats: int, warmup: int, device: torch.device) -> list[float]:
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1000.0)
    return times


def bench(
    cfg: ModelConfig,
    grid: EgoGrid,
    batch_size: int = 1,
    device: str = "cpu",
    threads: int | None = None,
    repeats: int = 20,
    warmup: int = 3,
    train_repeats: int | None = None,
    loss: LossConfig | None = None,
) -> dict[str, Any]:
    """Forward / training-step times (ms, medians) and peak memory of the post-BEV model of ``cfg`` on ``grid``.

    ``threads`` sets ``torch.set_num_threads`` for the call (restored after); ``train_repeats`` defaults to
    ``max(3, repeats // 4)`` (a training step costs ~3 forwards). Returns ``ms_per_forward``, ``params``
    (post-BEV), ``train_step_ms``, ``peak_mem_mb``, ``peak_mem_kind``, ``fusion``, ``variant``, ``device``,
    ``batch_size``, ``bev_channels``, ``sd_channels``, ``range_m``, ``resolution``, ``threads``, ``repeats``.
    """
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' requested but torch.cuda.is_available() is False")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    train_repeats = max(3, repeats // 4) if train_repeats is None else train_repeats
    try:
        rss_start = _rss_bytes()
        maxrss_start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        model = build_model(cfg.replace(bev_source="cached"), grid).to(dev)
        data = synthetic_batch(batch_size, grid, cfg.sd_channels, dev, cfg.n_direction)
        gen = torch.Generator(device="cpu").manual_seed(0)
        bev = torch.randn(batch_size, cfg.bev_channels, *grid.shape, generator=gen).to(dev)
        sd = data["sd"] if cfg.uses_sd else None

        model.eval()
        with torch.no_grad():
            forward = _timed(lambda: model.forward_post_bev(bev, sd), repeats, warmup, dev)

        model.train()
        criterion = PMapNetLoss(loss)
        optimizer = torch.optim.Adam(model.post_bev.parameters(), lr=5e-4, weight_decay=1e-7)

        def step() -> None:
            optimizer.zero_grad(set_to_none=True)
            total, _ = criterion(model.forward_post_bev(bev, sd), data)
            total.backward()
            optimizer.step()

        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
            train = _timed(step, train_repeats, 1, dev)
            peak_mb, kind = torch.cuda.max_memory_allocated(dev) / 2**20, "cuda-max-allocated"
        elif rss_start is not None:
            with _RssSampler() as sampler:
                train = _timed(step, train_repeats, 1, dev)
            peak_mb, kind = (sampler.peak - rss_start) / 2**20, "cpu-peak-rss-delta"
        else:
            train = _timed(step, train_repeats, 1, dev)
            grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - maxrss_start
            peak_mb, kind = grown_kb / 1024, "cpu-maxrss-growth"
        return {
            "ms_per_forward": statistics.median(forward),
            "params": model.post_bev_parameters(),
            "train_step_ms": statistics.median(train),
            "peak_mem_mb": round(float(peak_mb), 1),
            "peak_mem_kind": kind,
            "fusion": cfg.fusion,
            "variant": cfg.variant,
            "device": str(dev),
            "batch_size": batch_size,
            "bev_channels": cfg.bev_channels,
            "sd_channels": cfg.sd_channels,
            "range_m": list(grid.range_m),
            "resolution": grid.resolution,
            "threads": torch.get_num_threads(),
            "repeats": repeats,
        }
    finally:
        torch.set_num_threads(previous)
