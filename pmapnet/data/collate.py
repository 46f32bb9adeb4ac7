"""Batching: :func:`collate_batch`, torch's default collation, except for LiDAR points, whose clouds
differ in size: ``"points"`` (N_i, 5) per sample become (B, N, 5) float32, zero-padded to the batch's
largest cloud (or to ``pad_to``), with ``"points_mask"`` (B, N) float32 (1 = a real point, 0 = padding).
The encoder never counts a padded point (:mod:`pmapnet.models.bev.pointpillars`). The SD polyline tokens
(``sd_points``, ``sd_attributes``, ``sd_mask``) are padded to the batch's largest real-token count
(:func:`pmapnet.data.tokens.pad_tokens`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch.utils.data import default_collate

from ..errors import DataError
from .tokens import TOKEN_KEYS, pad_tokens

#: the keys :func:`collate_batch` pads instead of stacking
POINT_KEYS = ("points",)


def pad_points(clouds: Sequence[torch.Tensor], pad_to: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(points (B, N, C) zero-padded, mask (B, N) float32) of ``clouds`` (N_i, C); N = max(N_i, pad_to)."""
    if not clouds:
        raise DataError("no point clouds to batch")
    channels = {int(c.shape[1]) if c.dim() == 2 else -1 for c in clouds}
    if len(channels) != 1 or -1 in channels:
        shapes = sorted({tuple(c.shape) for c in clouds})
        raise DataError(f"point clouds must all be (N, C) with one C; got shapes {shapes[:3]}")
    n = max([int(c.shape[0]) for c in clouds] + [int(pad_to)])
    points = torch.zeros(len(clouds), n, channels.pop(), dtype=torch.float32)
    mask = torch.zeros(len(clouds), n, dtype=torch.float32)
    for i, cloud in enumerate(clouds):
        points[i, : cloud.shape[0]] = cloud
        mask[i, : cloud.shape[0]] = 1.0
    return points, mask


def collate_batch(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, Any]:
    """A batch of :class:`~pmapnet.data.MapDataset` items: ``default_collate`` for every key but the
    points, which :func:`pad_points` pads to the batch's largest cloud, adding ``points_mask``, and the
    SD tokens (:func:`~pmapnet.data.tokens.pad_tokens`)."""
    if not items:
        raise DataError("an empty batch")
    keys = [k for k in POINT_KEYS if k in items[0]]
    token_keys = list(TOKEN_KEYS) if TOKEN_KEYS[0] in items[0] else []
    rest = [{k: v for k, v in item.items() if k not in keys and k not in token_keys} for item in items]
    batch: dict[str, Any] = default_collate(rest)
    for key in keys:
        batch[key], batch[f"{key}_mask"] = pad_points([item[key] for item in items])
    if token_keys:
        batch.update(pad_tokens(items))
    return batch
