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

:func:`bench_mae` (``pmapnet bench --refine``) times the HD prior's MAE head alone
(:class:`~pmapnet.models.MapMAE`, ``forward`` on a (B, 4, H, W) map raster: the synthetic GT below as
[background, divider, ped_crossing, boundary]; in S+H the head reads the SD model's 4-channel
output instead, which costs the same), with the same measurements: the training step is forward +
:class:`PMapNetLoss` on the synthetic GT + backward + Adam over the MAE's parameters (what
pre-training and the refinement's head update cost; masking is not timed). For reference, P-MapNet's
own MAE head (``MapMAEHead``, patch 8, embed 768, depth 12: 116.7 M parameters of which 968 k are
unused) takes about 4.3 s a forward at 120 x 60 m @0.3 m, batch 1, on 2 CPU threads. ``params`` counts
all of our MAE's parameters (115.74 M at that size: it has none of the reference's unused ones).
"""

from __future__ import annotations

import math
import os
import resource
import statistics
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from sdprior.grid import EgoGrid

from .config import LossConfig, MAEConfig, ModelConfig
from .devices import resolve_device
from .losses import PMapNetLoss
from .models import build_mae, build_model
from .models.hd_prior.masking import to_map_channels
from .models.sd_tokens import token_vocab_sizes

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


def synthetic_tokens(
    batch_size: int, n: int, grid: EgoGrid, vocab_sizes: tuple[int, ...], device: torch.device, k: int = 11
) -> dict[str, Tensor]:
    """``n`` seeded SD polyline tokens per sample (all real): straight-ish 11-point pieces of 5-30 m at
    random places and headings in the patch (ego metres), random attributes within ``vocab_sizes``."""
    gen = torch.Generator().manual_seed(0)
    start = (torch.rand(batch_size, n, 1, 2, generator=gen) - 0.5) * torch.tensor([grid.range_x, grid.range_y])
    heading = torch.rand(batch_size, n, 1, generator=gen) * 2 * math.pi
    length = 5 + 25 * torch.rand(batch_size, n, 1, generator=gen)
    t = torch.linspace(0, 1, k)[None, None, :] * length
    points = start + torch.stack([t * torch.cos(heading), t * torch.sin(heading)], dim=-1)
    attributes = torch.stack([torch.randint(0, v, (batch_size, n), generator=gen) for v in vocab_sizes], dim=-1)
    mask = torch.ones(batch_size, n, dtype=torch.bool)
    return {"sd_points": points.to(device), "sd_attributes": attributes.to(device), "sd_mask": mask.to(device)}


def synthetic_cloud(n: int, seed: int = 0) -> Tensor:
    """(n, 5) float32 LiDAR-like points x, y, z, intensity, dt (ego frame, metres, seconds), seeded: three
    "sweeps" (dt 0 / 0.05 / 0.1 s) of ground points (z ≈ -1.8 m, denser near the sensor) and wall points
    (|y| 8-14 m, z up to 4 m); about 95 % of them fall in a 120 x 60 m patch."""
    gen = torch.Generator().manual_seed(seed)
    dt = torch.tensor([0.0, 0.05, 0.1])[torch.randint(0, 3, (n,), generator=gen)]
    r = torch.randn(n, generator=gen).abs() * 25 + 2.5
    theta = (torch.rand(n, generator=gen) * 2 - 1) * torch.pi
    x, y = r * torch.cos(theta), 0.5 * r * torch.sin(theta)
    wall = torch.rand(n, generator=gen) < 0.3
    y = torch.where(wall, torch.sign(y) * (8 + 6 * torch.rand(n, generator=gen)), y)
    z = torch.where(wall, -1.8 + 5.8 * torch.rand(n, generator=gen), -1.8 + 0.05 * torch.randn(n, generator=gen))
    intensity = 255 * torch.rand(n, generator=gen)
    return torch.stack([x, y, z, intensity, dt], dim=1).to(torch.float32)


#: a nuScenes-like rig (camera: yaw degrees CCW from the ego x axis, position x, y, z metres in the ego frame)
_NUSCENES_RIG = {
    "CAM_FRONT_LEFT": (55.0, 1.52, 0.49, 1.51),
    "CAM_FRONT": (0.0, 1.70, 0.02, 1.51),
    "CAM_FRONT_RIGHT": (-55.0, 1.50, -0.49, 1.52),
    "CAM_BACK_LEFT": (110.0, 1.04, 0.48, 1.56),
    "CAM_BACK": (180.0, 0.03, 0.00, 1.58),
    "CAM_BACK_RIGHT": (-110.0, 1.06, -0.47, 1.55),
}


def synthetic_cameras(
    batch_size: int, cameras: tuple[str, ...], image_size: tuple[int, int], seed: int = 0
) -> dict[str, Tensor]:
    """Camera inputs of ``batch_size`` samples, seeded: ``images`` (B, N, 3, h, w) uint8 noise,
    ``intrinsics`` (B, N, 3, 3) (nuScenes' 1266 px focal length at 1600 x 900, scaled to ``image_size`` =
    (h, w)) and ``cam_to_ego`` (B, N, 4, 4): level cameras at nuScenes' positions and yaws for its camera
    names, others evenly around a 1.5 m-high mast."""
    h, w = image_size
    n = len(cameras)
    gen = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (batch_size, n, 3, h, w), generator=gen, dtype=torch.uint8)
    k = torch.tensor([[1266.0 * w / 1600, 0.0, 816.0 * w / 1600], [0.0, 1266.0 * h / 900, 491.0 * h / 900], [0, 0, 1]])
    # camera axes (x right, y down, z forward) in a forward-looking ego frame (x forward, y left, z up)
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    poses = []
    for i, name in enumerate(cameras):
        yaw, x, y, z = _NUSCENES_RIG.get(name, (360.0 * i / n, 0.0, 0.0, 1.5))
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        pose = torch.eye(4)
        pose[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ base
        pose[:3, 3] = torch.tensor([x, y, z])
        poses.append(pose)
    return {
        "images": images,
        "intrinsics": k.expand(batch_size, n, 3, 3).clone(),
        "cam_to_ego": torch.stack(poses).expand(batch_size, n, 4, 4).clone(),
    }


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


def _measure(
    forward: Callable[[], dict[str, Tensor]],
    module: torch.nn.Module,
    trained: Iterable[torch.nn.Parameter],
    data: dict[str, Tensor],
    dev: torch.device,
    repeats: int,
    warmup: int,
    train_repeats: int,
    loss: LossConfig | None,
    rss_start: int | None,
    maxrss_start: int,
) -> dict[str, Any]:
    """The shared timing of :func:`bench` and :func:`bench_mae`: ``forward()`` in eval mode without
    autograd, then training steps (``forward()`` + :class:`PMapNetLoss` on ``data`` + backward + Adam over
    ``trained``) with the peak memory (see the module docstring)."""
    module.eval()
    with torch.no_grad():
        times = _timed(forward, repeats, warmup, dev)

    module.train()
    criterion = PMapNetLoss(loss)
    optimizer = torch.optim.Adam(trained, lr=5e-4, weight_decay=1e-7)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        total, _ = criterion(forward(), data)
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
        "ms_per_forward": statistics.median(times),
        "train_step_ms": statistics.median(train),
        "peak_mem_mb": round(float(peak_mb), 1),
        "peak_mem_kind": kind,
    }


@contextmanager
def _threads(threads: int | None) -> Iterator[None]:
    """``torch.set_num_threads(threads)`` for the block (None: unchanged), restored after."""
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _memory_baseline() -> tuple[int | None, int]:
    """(RSS bytes or None, ru_maxrss kB) now: what :func:`_measure`'s peak memory is relative to."""
    return _rss_bytes(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _device(device: str) -> torch.device:
    """The bench device: ``cpu`` or ``cuda`` (one-line ConfigError naming ``device`` without CUDA)."""
    return torch.device(resolve_device(device, key="device").type)


@dataclass
class _Subject:
    """What a bench times: ``forward()``, the module (eval/train mode), the trained parameters, the
    synthetic batch the loss reads, the parameter count it reports and its own result keys."""

    forward: Callable[[], dict[str, Tensor]]
    module: torch.nn.Module
    trained: Iterable[torch.nn.Parameter]
    data: dict[str, Tensor]
    params: int
    keys: dict[str, Any]


def _bench(
    build: Callable[[torch.device], _Subject],
    grid: EgoGrid,
    batch_size: int,
    device: str,
    threads: int | None,
    repeats: int,
    warmup: int,
    train_repeats: int | None,
    loss: LossConfig | None,
) -> dict[str, Any]:
    """The shared frame of :func:`bench` and :func:`bench_mae`: the device, the threads, the memory baseline
    taken before the subject is built, the measurement and the result object."""
    dev = _device(device)
    train_repeats = max(3, repeats // 4) if train_repeats is None else train_repeats
    with _threads(threads):
        rss_start, maxrss_start = _memory_baseline()
        subject = build(dev)
        measured = _measure(
            subject.forward,
            subject.module,
            subject.trained,
            subject.data,
            dev,
            repeats,
            warmup,
            train_repeats,
            loss,
            rss_start,
            maxrss_start,
        )
        return {
            "ms_per_forward": measured["ms_per_forward"],
            "params": subject.params,
            "train_step_ms": measured["train_step_ms"],
            "peak_mem_mb": measured["peak_mem_mb"],
            "peak_mem_kind": measured["peak_mem_kind"],
            **subject.keys,
            "device": str(dev),
            "batch_size": batch_size,
            "range_m": list(grid.range_m),
            "resolution": grid.resolution,
            "threads": torch.get_num_threads(),
            "repeats": repeats,
        }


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
    bev: bool = False,
    points: int = 81920,
    tokens: int = 200,
) -> dict[str, Any]:
    """Forward / training-step times (ms, medians) and peak memory of the post-BEV model of ``cfg`` on ``grid``.

    With ``cfg.sd_input`` tokens / both, the SD polyline tokens are ``tokens`` synthetic 11-point pieces
    per sample (:func:`synthetic_tokens`), all real (no padding); the result adds ``sd_input`` and ``tokens``.

    ``threads`` sets ``torch.set_num_threads`` for the call (restored after); ``train_repeats`` defaults to
    ``max(3, repeats // 4)`` (a training step costs ~3 forwards). Returns ``ms_per_forward``, ``params``
    (post-BEV), ``train_step_ms``, ``peak_mem_mb``, ``peak_mem_kind``, ``fusion``, ``variant``, ``device``,
    ``batch_size``, ``bev_channels``, ``sd_channels``, ``range_m``, ``resolution``, ``threads``, ``repeats``.

    With ``bev`` (and ``cfg.bev_source`` not ``cached``) the BEV source is also timed alone (:func:`bench_bev_source`):
    ``bev_source``, ``bev_ms_per_forward``, ``bev_params`` (and ``points``, the cloud size per sample, for a
    source that reads LiDAR points: ``lidar``, ``lidar+observed``...; ``cameras``, ``image_size`` for one
    that reads images: ``camera``, ``camera+lidar``).
    """

    def build(dev: torch.device) -> _Subject:
        model = build_model(cfg.replace(bev_source="cached"), grid).to(dev)
        data = synthetic_batch(batch_size, grid, cfg.sd_channels, dev, cfg.n_direction)
        gen = torch.Generator(device="cpu").manual_seed(0)
        bev = torch.randn(batch_size, cfg.bev_channels, *grid.shape, generator=gen).to(dev)
        sd = data["sd"] if model.uses_sd else None
        keys = {"fusion": cfg.fusion, "variant": cfg.variant, "bev_channels": cfg.bev_channels,
                "sd_channels": cfg.sd_channels}  # fmt: skip
        sd_tokens = None
        if model.uses_sd and cfg.sd_input != "raster":
            vocab = token_vocab_sizes(cfg.token_vocab)
            sd_tokens = synthetic_tokens(batch_size, tokens, grid, vocab, dev)
            keys.update(sd_input=cfg.sd_input, tokens=tokens)
        forward = lambda: model.forward_post_bev(bev, sd, sd_tokens)  # noqa: E731
        return _Subject(forward, model, model.post_bev.parameters(), data, model.post_bev_parameters(), keys)

    result = _bench(build, grid, batch_size, device, threads, repeats, warmup, train_repeats, loss)
    if bev and cfg.bev_source != "cached":
        with _threads(threads):
            result.update(bench_bev_source(cfg, grid, batch_size, _device(device), repeats, warmup, points))
    return result


def bench_bev_source(
    cfg: ModelConfig,
    grid: EgoGrid,
    batch_size: int,
    device: torch.device,
    repeats: int = 20,
    warmup: int = 3,
    points: int = 81920,
) -> dict[str, Any]:
    """The BEV source of ``cfg`` alone (eval mode, no autograd; channels-last in the fast variant, as the
    model runs it): ``bev_source``, ``bev_ms_per_forward`` (median), ``bev_params`` and, for a source that
    reads LiDAR points, ``points`` (:func:`synthetic_cloud` of that size per sample, no padding); for one
    that reads camera images, ``cameras`` and ``image_size`` (:func:`synthetic_cameras`: ``model.camera``'s
    cameras and image size)."""
    from .models.bev import make_bev_source
    from .models.heads import to_memory_format

    source = make_bev_source(cfg, grid).to(device).eval()
    if cfg.variant == "fast":
        to_memory_format(source, torch.channels_last)
    data: dict[str, Tensor] = synthetic_batch(batch_size, grid, cfg.sd_channels, device, cfg.n_direction)
    data["index"] = torch.arange(batch_size, device=device)
    keys: dict[str, Any] = {"bev_source": cfg.bev_source}
    if "points" in source.requires:
        clouds = torch.stack([synthetic_cloud(points, seed=i) for i in range(batch_size)])
        data["points"] = clouds.to(device)
        data["points_mask"] = torch.ones(batch_size, points, device=device)
        keys["points"] = points
    if "images" in source.requires:
        cams = cfg.camera
        for key, value in synthetic_cameras(batch_size, cams.cameras, cams.image_size).items():
            data[key] = value.to(device)
        keys["cameras"], keys["image_size"] = len(cams.cameras), list(cams.image_size)
    if "bev" in source.requires:
        gen = torch.Generator(device="cpu").manual_seed(0)
        data["bev"] = torch.randn(batch_size, cfg.bev_channels, *grid.shape, generator=gen).to(device)
    with torch.no_grad():
        times = _timed(lambda: source(data), repeats, warmup, device)
    keys.update(bev_ms_per_forward=statistics.median(times), bev_params=sum(p.numel() for p in source.parameters()))
    return keys


def bench_mae(
    cfg: MAEConfig | None = None,
    grid: EgoGrid | None = None,
    batch_size: int = 1,
    device: str = "cpu",
    threads: int | None = None,
    repeats: int = 20,
    warmup: int = 3,
    train_repeats: int | None = None,
    loss: LossConfig | None = None,
) -> dict[str, Any]:
    """Forward / training-step times (ms, medians) and peak memory of the MAE head of ``cfg``
    (a :class:`~pmapnet.config.MAEConfig`; None = ``MAEConfig()``, P-MapNet's size) on ``grid`` (None =
    120 x 60 m @0.3 m), input (``batch_size``, 4, H, W); see the module docstring. Returns the keys of
    :func:`bench` that apply (``ms_per_forward``, ``params`` — all of the MAE's —, ``train_step_ms``,
    ``peak_mem_mb``, ``peak_mem_kind``, ``variant``, ``device``, ``batch_size``, ``range_m``,
    ``resolution``, ``threads``, ``repeats``) plus ``model`` = ``"mae"``, ``patch``, ``embed_dim`` (the ViT
    width, ``MAEConfig.vit_dim``; the JSON key predates the rename), ``depth``, ``heads`` and ``tokens``
    (ViT tokens per sample)."""
    mae_cfg = MAEConfig() if cfg is None else cfg
    on = EgoGrid.make((120.0, 60.0), 0.3) if grid is None else grid

    def build(dev: torch.device) -> _Subject:
        mae = build_mae(mae_cfg, on).to(dev)
        data = synthetic_batch(batch_size, on, 1, dev, mae_cfg.n_direction)
        x = to_map_channels(data["gt"])
        h, w = on.shape
        keys = {"model": "mae", "variant": mae_cfg.variant, "patch": mae_cfg.patch, "embed_dim": mae_cfg.vit_dim,
                "depth": mae_cfg.depth, "heads": mae_cfg.heads,
                "tokens": -(-h // mae_cfg.patch) * -(-w // mae_cfg.patch)}  # fmt: skip
        params = sum(p.numel() for p in mae.parameters())
        return _Subject(lambda: mae(x), mae, mae.parameters(), data, params, keys)

    return _bench(build, on, batch_size, device, threads, repeats, warmup, train_repeats, loss)
