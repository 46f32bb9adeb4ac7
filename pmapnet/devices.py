"""The one device resolver and the one autocast rule of pmapnet (training, evaluation and bench alike)."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch

from .config import DEVICES
from .errors import ConfigError


def resolve_device(name: str = "auto", local_rank: int = 0, key: str = "train.device") -> torch.device:
    """``auto`` (CUDA when available), ``cpu`` or ``cuda`` (device ``local_rank``); ``key`` names the setting
    in the :class:`~pmapnet.errors.ConfigError` for an unknown name or CUDA without a CUDA device."""
    if name not in DEVICES:
        raise ConfigError(f"{key}: unknown value {name!r}; use one of: {', '.join(DEVICES)}", key=key)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{key} is 'cuda' but no CUDA device is available (use cpu)", key=key)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def autocast(device: torch.device, amp: bool) -> AbstractContextManager:
    """bfloat16 autocast on CUDA when ``amp`` (CPU runs float32)."""
    if amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()
