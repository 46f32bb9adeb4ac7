"""The three output heads every map model shares, and a memory-format helper."""

from __future__ import annotations

import torch
from torch import nn

#: output keys of the three heads, in head order: segmentation logits (B, 4, H, W: bg, divider,
#: ped_crossing, boundary), instance embedding (B, instance_dim, H, W), direction logits (B, 37, H, W)
HEAD_KEYS: tuple[str, ...] = ("seg", "embedding", "direction")


def to_memory_format(module: nn.Module, memory_format: torch.memory_format) -> nn.Module:
    """``module.to(memory_format=...)`` (in place; the 4-d parameters and buffers change layout)."""
    return module.to(memory_format=memory_format)  # type: ignore[call-overload]
