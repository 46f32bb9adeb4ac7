"""Masking of the 4-channel map raster for the HD prior's pre-training (P-MapNet's masked autoencoder).

The map raster is ``[bg, divider, ped_crossing, boundary]`` (:func:`to_map_channels`, bg = no class, as
P-MapNet's semantic masks and :func:`pmapnet.losses.seg_target`). :func:`mask_map` hides patches of it in
two GROUPS, each with its own patches: the divider + ped_crossing channels (1, 2) and the boundary
channel (3), as P-MapNet's 120 m pre-training config does.

What "masked" means (P-MapNet zeroes masked GT so that it reads as background, with its background channel
re-derived from the masked classes): in a group's masked patches the group's class channels are set to 0;
the bg channel is re-derived there as ``1 - max`` of the remaining class channels, so a hidden line pixel
reads as background (bg 1) unless another, visible class covers it. There is no mask token or mask
indicator channel: the model cannot tell hidden map from empty map, which is also what it sees when it
refines an SD model's prediction with gaps.

Modes (:class:`~pmapnet.config.MaskConfig`):

- ``random``: per sample an n × n patch grid, n drawn uniformly from ``grid_counts`` (one n per sample,
  shared by both groups). Patch (i, j) covers rows ``floor(y · n / H) = i`` and columns
  ``floor(x · n / W) = j`` (equal patches when n divides H and W; otherwise they differ by one pixel).
  Per group exactly ``round(r · n²)`` patches are masked, chosen uniformly without replacement (a seeded
  random ranking of the patches, as MAE's shuffle); r is ``ratio`` when set, otherwise per sample
  r1 ~ U(``ratio_range``) for divider + ped and r2 ~ U(``boundary_ratio_range``) for boundary.
  P-MapNet draws its masks per patch in its own way (MODEL_REFERENCE.md); we fix the count per sample,
  which makes the pixel ratio exact up to rounding and the patch-size unevenness.
- ``grid``: the checkerboard of a ``grid_count`` × ``grid_count`` grid: exactly every other patch is
  masked, the same patches for both groups; which colour is masked is drawn per sample (seeded), so both
  halves of the map get reconstructed over an epoch. ``ratio`` is not used (0.5 by construction; for odd
  ``grid_count`` (n² ± 1) / 2 of the n² patches).
- ``none``: nothing masked.

Determinism: every draw is the counter-based hash :func:`~.hashing.uniform` / :func:`~.hashing.hash_keys`
of (``seed``, stream, sample index, epoch, group, patch), vectorised over the batch (no Python loop over
samples, patches or pixels): the same sample gets the same mask in any batch, on any device.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ...config import MaskConfig
from ..hashing import Stream, hash_keys, uniform

#: channels of the map raster and the two masking groups (divider + ped_crossing, boundary)
MAP_CHANNELS: tuple[str, ...] = ("bg", "divider", "ped_crossing", "boundary")
GROUP_CHANNELS: tuple[tuple[int, ...], ...] = ((1, 2), (3,))
_NO_PATCH = 1 << 31  # ranks after every hashed score (hash values are < 2**31)


def to_map_channels(gt: Tensor) -> Tensor:
    """(B, 4, H, W) float32 map raster [bg, divider, ped_crossing, boundary] from gt (B, 3, H, W) 0/1;
    bg = 1 where no class is set."""
    if gt.dim() != 4 or gt.shape[1] != 3:
        raise ValueError(f"gt must be (B, 3, H, W); got {tuple(gt.shape)}")
    gt = (gt > 0).to(torch.float32)
    return torch.cat([1.0 - gt.amax(dim=1, keepdim=True), gt], dim=1)


def _patch_index(size: int, n: Tensor) -> Tensor:
    """(B, size) patch index ``floor(p · n / size)`` of each pixel p for per-sample grid counts n (B,)."""
    p = torch.arange(size, dtype=torch.int64, device=n.device)
    return (p[None, :] * n[:, None]) // size


def _random_groups(shape: tuple[int, int, int], cfg: MaskConfig, idx: Tensor, epoch: Tensor | int) -> Tensor:
    """(B, 2, H, W) bool: the masked pixels of each group, ``random`` mode."""
    b, h, w = shape
    dev = idx.device
    counts = torch.tensor(cfg.grid_counts, dtype=torch.int64, device=dev)
    pick = (uniform(cfg.seed, Stream.MASK_GRID, idx, epoch) * len(cfg.grid_counts)).to(torch.int64)
    n = counts[pick.clamp_max(len(cfg.grid_counts) - 1)]  # (B,)
    groups = torch.arange(2, dtype=torch.int64, device=dev)
    if cfg.ratio is None:
        low = torch.tensor([cfg.ratio_range[0], cfg.boundary_ratio_range[0]], device=dev)
        high = torch.tensor([cfg.ratio_range[1], cfg.boundary_ratio_range[1]], device=dev)
        ratio = low + uniform(cfg.seed, Stream.MASK_RATIO, idx[:, None], epoch, groups[None, :]) * (high - low)
    else:
        ratio = torch.full((b, 2), cfg.ratio, device=dev)
    n_max = max(cfg.grid_counts)
    i = torch.arange(n_max, dtype=torch.int64, device=dev)
    score = hash_keys(  # (B, 2, n_max, n_max) random ranking keys of the patches
        cfg.seed, Stream.MASK_PATCH, idx[:, None, None, None], epoch, groups[None, :, None, None], i[:, None], i
    )
    valid = (i[None, :, None] < n[:, None, None]) & (i[None, None, :] < n[:, None, None])  # (B, n_max, n_max)
    score = torch.where(valid[:, None], score, torch.full_like(score, _NO_PATCH)).flatten(2)
    rank = score.argsort(dim=-1, stable=True).argsort(dim=-1, stable=True)  # (B, 2, n_max²)
    k = torch.floor(ratio * (n * n)[:, None].to(torch.float32) + 0.5).to(torch.int64)  # (B, 2) patches to mask
    chosen = rank < k[:, :, None]
    patch = _patch_index(h, n)[:, :, None] * n_max + _patch_index(w, n)[:, None, :]  # (B, H, W)
    return chosen.gather(2, patch.flatten(1)[:, None, :].expand(b, 2, h * w)).view(b, 2, h, w)


def _grid_groups(shape: tuple[int, int, int], cfg: MaskConfig, idx: Tensor, epoch: Tensor | int) -> Tensor:
    """(B, 2, H, W) bool: the checkerboard of ``grid_count`` × ``grid_count`` patches (seeded colour)."""
    b, h, w = shape
    n = torch.full((1,), cfg.grid_count, dtype=torch.int64, device=idx.device)
    phase = (uniform(cfg.seed, Stream.MASK_PHASE, idx, epoch) < 0.5).to(torch.int64)  # (B,)
    parity = _patch_index(h, n)[0][:, None] + _patch_index(w, n)[0][None, :]  # (H, W)
    masked = (parity[None] + phase[:, None, None]) % 2 == 1
    return masked[:, None].expand(b, 2, h, w)


def mask_map(x: Tensor, cfg: MaskConfig, index: Tensor, epoch: int | Tensor) -> tuple[Tensor, Tensor]:
    """Mask the map raster ``x`` (B, 4, H, W) [bg, divider, ped_crossing, boundary] (module docstring).

    ``index`` (B,) int64 global sample indices and ``epoch`` seed the draws with ``cfg.seed``. Returns
    (masked input (B, 4, H, W) float32, ``masked`` (B, 4, H, W) bool): ``masked[:, c]`` for c = 1, 2, 3 is
    True where class channel c was zeroed (its group's masked patches, whatever the content), and
    ``masked[:, 0]`` where any group was masked (bg re-derived there). Mode ``none``: (x, all False).
    """
    if x.dim() != 4 or x.shape[1] != len(MAP_CHANNELS):
        raise ValueError(f"x must be (B, 4, H, W) [bg, divider, ped_crossing, boundary]; got {tuple(x.shape)}")
    x = x.to(torch.float32)
    b, _, h, w = x.shape
    if cfg.mode == "none":
        return x, torch.zeros(x.shape, dtype=torch.bool, device=x.device)
    idx = index.reshape(-1).to(device=x.device, dtype=torch.int64)
    if idx.numel() != b:
        raise ValueError(f"index must have one entry per sample ({b}); got {idx.numel()}")
    draw = _random_groups if cfg.mode == "random" else _grid_groups
    groups = draw((b, h, w), cfg, idx, epoch)  # (B, 2, H, W)
    lines, boundary = groups[:, 0:1], groups[:, 1:2]
    hidden = torch.cat([lines, lines, boundary], dim=1)  # channels 1, 2, 3
    classes = x[:, 1:].masked_fill(hidden, 0.0)
    any_hidden = lines | boundary
    bg = torch.where(any_hidden, 1.0 - classes.amax(dim=1, keepdim=True), x[:, :1])
    return torch.cat([bg, classes], dim=1), torch.cat([any_hidden, hidden], dim=1)
