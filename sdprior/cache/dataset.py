"""`CacheDataset`: a map-style dataset over a training cache (torch-compatible, no torch import)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ..errors import CacheError
from .build import _chunk_done, read_manifest


class CacheDataset:
    """Samples of a cache: ``ds[i]`` -> dict with the arrays (``sd``, and ``gt`` when cached), ``pose``
    ((3,) float64 city x, y metres, yaw degrees), ``index``, ``sample_id`` and ``city``.

    Implements ``__len__``/``__getitem__``, so it can be handed to ``torch.utils.data.DataLoader``
    directly (the default collate turns the arrays into tensors; ``city`` is ``""`` where unknown, so
    it collates). Chunks are opened by memory map on first use in each process, so reading sample i is
    O(1) and worker processes share the page cache. Arrays are writable copies by default;
    ``copy=False`` returns read-only views into the memory map instead (no copy at all).
    """

    def __init__(
        self, path: str | Path, arrays: Sequence[str] | None = None, check_complete: bool = True, copy: bool = True
    ) -> None:
        self.path = Path(path)
        self.copy = copy
        self.manifest = read_manifest(self.path)
        available = list(self.manifest["arrays"])
        self.arrays = list(arrays) if arrays is not None else available
        unknown = [a for a in self.arrays if a not in available]
        if unknown:
            raise CacheError(
                f"{self.path}: no array {', '.join(unknown)} in this cache (it has {', '.join(available)})"
            )
        index = pq.read_table(self.path / "index.parquet")
        self._chunk = index.column("chunk").to_numpy()
        self._offset = index.column("offset").to_numpy()
        self.poses = np.column_stack([index.column(c).to_numpy() for c in ("x", "y", "yaw_deg")])
        self.sample_ids = index.column("sample_id").to_pylist()
        self.cities = [c or "" for c in index.column("city").to_pylist()]
        if check_complete:
            missing = [c for c in range(self.manifest["n_chunks"]) if not _chunk_done(self.path, c)]
            if missing:
                raise CacheError(
                    f"{self.path}: cache incomplete ({len(missing)} of {self.manifest['n_chunks']} chunks missing, "
                    f"first {missing[0]}); rerun the same 'sdprior cache' command to finish it"
                )
        self._maps: dict[tuple[str, int], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._chunk)

    def _array(self, name: str, chunk: int) -> np.ndarray:
        key = (name, chunk)
        mapped = self._maps.get(key)
        if mapped is None:
            path = self.path / "chunks" / f"{name}-{chunk:05d}.npy"
            try:
                mapped = np.load(path, mmap_mode="r")
            except FileNotFoundError:
                raise CacheError(f"{self.path}: chunk {chunk} is missing; rerun 'sdprior cache'") from None
            self._maps[key] = mapped
        return mapped

    def __getitem__(self, i: int) -> dict[str, Any]:
        n = len(self._chunk)
        if not -n <= i < n:
            raise IndexError(f"sample index {i} out of range for a cache of {n} samples")
        i = int(i) % n
        chunk, offset = int(self._chunk[i]), int(self._offset[i])
        item: dict[str, Any] = {name: self._array(name, chunk)[offset] for name in self.arrays}
        if self.copy:
            item = {name: array.copy() for name, array in item.items()}
        item.update(pose=self.poses[i].copy(), index=i, sample_id=self.sample_ids[i], city=self.cities[i])
        return item

    def __getstate__(self) -> dict[str, Any]:  # memory maps are reopened in each worker process
        state = dict(self.__dict__)
        state["_maps"] = {}
        return state
