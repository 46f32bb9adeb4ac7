"""Sampling and loading: which samples each process takes in each step (:class:`GlobalBatchSampler`,
:class:`ShardSampler`) and the seeded DataLoader over a :class:`~.dataset.MapDataset` (:func:`make_loader`).

Order and seeding: epoch ``e`` visits the training samples in a permutation drawn from
``torch.Generator`` seeded with ``train.seed + e`` (as ``DistributedSampler`` does); global batch ``k``
is its samples ``[k·B, (k+1)·B)`` (the last incomplete batch is dropped); with ``W`` processes rank
``r`` takes the elements ``r, r+W, ...`` of each global batch (B/W each; ``B`` must divide by ``W``).
(``DistributedSampler`` itself is not used: it pads the epoch with repeated samples when W does not
divide N, which one process never sees.) Resuming skips the global batches already trained.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from ..errors import ConfigError, DataError
from .collate import collate_batch


class GlobalBatchSampler(Sampler[list[tuple[int, int]]]):
    """This rank's share of each global batch of an epoch, as ``(epoch, index)`` keys of
    :class:`~.dataset.MapDataset` (see the module docstring for the order)."""

    def __init__(self, n: int, batch_size: int, world_size: int = 1, rank: int = 0, seed: int = 0) -> None:
        if batch_size % world_size:
            raise ConfigError(
                f"train.batch_size {batch_size} is the global batch; it must be a multiple of the "
                f"{world_size} processes"
            )
        if n < batch_size:
            raise DataError(f"the training cache has {n} samples, fewer than one batch of {batch_size}")
        self.n, self.batch_size, self.world_size, self.rank, self.seed = n, batch_size, world_size, rank, seed
        self.epoch, self.skip = 0, 0

    @property
    def batches_per_epoch(self) -> int:
        return self.n // self.batch_size

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Epoch to draw, and the global batches at its start to leave out (already trained)."""
        self.epoch, self.skip = int(epoch), int(skip)

    def order(self, epoch: int) -> list[int]:
        g = torch.Generator()
        g.manual_seed(self.seed + epoch)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        order = self.order(self.epoch)
        for k in range(self.skip, self.batches_per_epoch):
            batch = order[k * self.batch_size : (k + 1) * self.batch_size]
            yield [(self.epoch, i) for i in batch[self.rank :: self.world_size]]

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch - self.skip)


class ShardSampler(Sampler[list[int]]):
    """Validation: rank ``r`` takes samples ``r, r+W, ...`` in batches (every sample once over the ranks)."""

    def __init__(self, n: int, batch_size: int, world_size: int = 1, rank: int = 0) -> None:
        self.indices = list(range(rank, n, world_size))
        self.batch_size = batch_size

    def __iter__(self) -> Iterator[list[int]]:
        for start in range(0, len(self.indices), self.batch_size):
            yield self.indices[start : start + self.batch_size]

    def __len__(self) -> int:
        return -(-len(self.indices) // self.batch_size)


def _worker_init(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(dataset: Dataset, batch_sampler: Sampler, workers: int, seed: int, pin: bool) -> DataLoader:
    """A DataLoader over ``dataset`` with its own seeded generator (it never draws from the global RNG)
    and, with workers, persistent ``spawn`` workers (OpenCV, used to draw online SD rasters, may deadlock
    in forked children); batches by :func:`~.collate.collate_batch` (LiDAR points padded, with a mask)."""
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs.update(multiprocessing_context="spawn", persistent_workers=True, worker_init_fn=_worker_init)
    return DataLoader(
        dataset,
        batch_sampler=batch_sampler,
        num_workers=workers,
        collate_fn=collate_batch,
        pin_memory=pin,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )
