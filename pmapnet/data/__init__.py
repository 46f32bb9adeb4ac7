"""Torch data over sdprior caches: the dataset (:mod:`.dataset`: :class:`MapDataset`, the SD input
modes, cached BEV features, cache checks), LiDAR points (:mod:`.points`: crop and cap; :mod:`.collate`:
padded batches with a mask) and how it is sampled and loaded (:mod:`.sampling`)."""

from __future__ import annotations

from .collate import collate_batch, pad_points
from .dataset import (
    SD_MODES,
    MapDataset,
    SDInput,
    cache_channels,
    check_compatible,
    check_same_grid,
    default_bev_dir,
    grid_text,
    open_cache,
    shift_poses,
)
from .sampling import GlobalBatchSampler, ShardSampler, make_loader

__all__ = [
    "SD_MODES",
    "GlobalBatchSampler",
    "MapDataset",
    "SDInput",
    "ShardSampler",
    "cache_channels",
    "check_compatible",
    "check_same_grid",
    "collate_batch",
    "default_bev_dir",
    "grid_text",
    "make_loader",
    "open_cache",
    "pad_points",
    "shift_poses",
]
