"""Reading raster sets to evaluate: an ``.npy`` array (memory-mapped) or one array of a training cache.

Both are returned as :class:`~sdprior.metrics.inputs.RasterSource` objects (``shape`` and slicing by
sample), so :func:`sdprior.metrics.evaluate` reads them batch by batch and large sets need little memory.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputFileError, first_line

if TYPE_CHECKING:
    from ..cache import CacheDataset


class CacheRasters:
    """(N, C, H, W) read-only view of one array of a training cache, read sample by sample.

    Wraps :class:`sdprior.cache.CacheDataset` (memory-mapped chunks), so only the samples asked for are
    read. Supports ``shape``, ``ndim``, ``dtype``, ``len()``, an integer index (one (C, H, W) sample) and
    a slice (an (n, C, H, W) ndarray).
    """

    def __init__(self, dataset: CacheDataset, name: str, path: Path) -> None:
        if len(dataset) == 0:
            raise InputFileError(f"cache {path} holds no samples")
        first = np.asarray(dataset[0][name])
        self._dataset, self._name, self.path = dataset, name, path
        self.shape: tuple[int, ...] = (len(dataset), *first.shape)
        self.ndim, self.dtype = len(self.shape), first.dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: int | slice) -> np.ndarray:
        if isinstance(index, slice):
            rows = range(*index.indices(self.shape[0]))
            out = np.empty((len(rows), *self.shape[1:]), self.dtype)
            for k, i in enumerate(rows):
                out[k] = self._dataset[i][self._name]
            return out
        return np.asarray(self._dataset[index][self._name])


def load_rasters(path: str | Path, array: str = "gt") -> np.ndarray | CacheRasters:
    """(N, C, H, W) rasters from an ``.npy`` file (memory-mapped; a (C, H, W) array gets N = 1) or from a
    cache directory (its array ``array``, e.g. ``"gt"``, ``"pred"`` or ``"sd"``).

    Raises :class:`~sdprior.errors.InputFileError` for a missing or unreadable file, an ``.npz``
    archive or an array that is not (N, C, H, W), and :class:`~sdprior.errors.CacheError` for a
    directory that is not a cache or lacks the array.
    """
    path = Path(path)
    if path.is_dir():
        from ..cache import CacheDataset

        data = CacheRasters(CacheDataset(path, arrays=[array], copy=False), array, path)
        if data.ndim != 4:
            raise InputFileError(f"cache {path}: array {array!r} has shape {data.shape}; expected (N, C, H, W)")
        return data
    if not path.exists():
        raise InputFileError(f"file not found: {path}")
    try:
        loaded = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputFileError(f"{path} is not a readable .npy array ({first_line(exc)})") from None
    if not isinstance(loaded, np.ndarray):  # an .npz archive
        loaded.close()
        raise InputFileError(f"{path} is an .npz archive; save one (N, C, H, W) array with numpy.save (.npy)")
    if loaded.ndim == 3:
        loaded = loaded[None]
    if loaded.ndim != 4:
        raise InputFileError(f"{path} holds an array of shape {loaded.shape}; expected (N, C, H, W)")
    return loaded
