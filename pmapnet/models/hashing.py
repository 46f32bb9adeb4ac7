"""Counter-based random numbers in plain torch integer ops (no generator state).

``uniform(seed, stream, index, epoch, *counters)`` maps integer keys to floats in [0, 1): the same keys give
the same number on any device, in any batch composition, under ``torch.compile`` (no ``.item()``, no Python
control flow on values). Every value is kept below 2**31 so that each product fits in int64 (no reliance
on overflow wrap-around). It is a 31-bit variant of the "lowbias32" integer hash, fine for simulation
noise, not for cryptography.
"""

from __future__ import annotations

import torch
from torch import Tensor


class Stream:
    """The hash stream of each kind of random draw, in one table so that no two draws share one: the
    observed-BEV simulation (1-4), SD dropout (5) and the MAE masking (11-14). A new kind of draw takes
    a new number here."""

    INSTANCE = 1
    CELL = 2
    OCCLUDER = 3
    FALSE_POSITIVE = 4
    SD_DROPOUT = 5
    MASK_GRID = 11
    MASK_RATIO = 12
    MASK_PATCH = 13
    MASK_PHASE = 14


_MASK = (1 << 31) - 1
_M1 = 0x2C1B3C6D
_M2 = 0x297A2D39
_GOLD = 0x61C88647  # 2**32 / phi, folded below 2**31


def mix(x: Tensor) -> Tensor:
    """Hash of int64 values in [0, 2**31) to int64 values in [0, 2**31)."""
    x = x & _MASK
    x = ((x ^ (x >> 16)) * _M1) & _MASK
    x = ((x ^ (x >> 15)) * _M2) & _MASK
    return x ^ (x >> 16)


def combine(h: Tensor, value: Tensor | int) -> Tensor:
    """Fold one more key into a running hash ``h`` (broadcasts)."""
    v = torch.as_tensor(value, dtype=torch.int64, device=h.device) & _MASK
    return mix(h ^ ((v * _GOLD + 0x3C6EF372) & _MASK))


def hash_keys(*keys: Tensor | int) -> Tensor:
    """Hash of a tuple of integer keys (tensors broadcast together), int64 in [0, 2**31)."""
    tensors = [k for k in keys if isinstance(k, Tensor)]
    device = tensors[0].device if tensors else None
    h = torch.full((), 0x1B873593, dtype=torch.int64, device=device)
    for key in keys:
        h = combine(h, key)
    return h


def uniform(*keys: Tensor | int) -> Tensor:
    """float32 uniform in [0, 1) from integer keys (tensors broadcast together)."""
    return hash_keys(*keys).to(torch.float32) * (1.0 / (1 << 31))
