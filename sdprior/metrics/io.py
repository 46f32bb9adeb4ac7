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


#: the first bytes of an .npy file and of a zip archive (.npz)
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"


def load_rasters(path: str | Path, array: str = "gt") -> np.ndarray | CacheRasters:
    """(N, C, H, W) rasters from an ``.npy`` file (memory-mapped; a (C, H, W) array gets N = 1), an
    ``.npz`` archive (its array ``array``, or its only array; read into memory) or a cache directory
    (its array ``array``, e.g. ``"gt"``, ``"instances"``, ``"pred"`` or ``"sd"``).

    The format is told by the file's content, not its name. Raises
    :class:`~sdprior.errors.InputFileError` for a missing, empty or unreadable file, a file that is
    not a NumPy array (a CSV or other text file...), an array of Python objects, an archive without
    that array, or an array that is not (N, C, H, W); and :class:`~sdprior.errors.CacheError` for a
    directory that is not a cache or lacks the array (the message lists the arrays it has).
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
        with path.open("rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or first_line(exc)}") from None
    if head.startswith(_ZIP_MAGIC):
        return _nchw(_from_npz(path, array), path)
    if not head.startswith(_NPY_MAGIC):
        raise InputFileError(f"{path} is not a .npy array ({_describe(head)}); save the rasters with numpy.save")
    try:
        loaded = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputFileError(f"{path} is not a readable .npy array ({_load_problem(exc)})") from None
    return _nchw(loaded, path)


def _describe(head: bytes) -> str:
    """What a file that is not an .npy array looks like, from its first bytes."""
    if not head:
        return "the file is empty"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return "no NumPy header: unknown binary format"
    if text.isprintable() or all(c.isprintable() or c in "\r\n\t" for c in text):
        first = text.splitlines()[0] if text.strip() else text
        return f"it is a text file starting {first[:30]!r}"
    return "no NumPy header: unknown binary format"


def _load_problem(exc: BaseException) -> str:
    """The reason numpy could not read an .npy file, in words."""
    message = first_line(exc)
    if "object" in message.lower() or "pickle" in message.lower():
        return "it holds Python objects, not numbers"
    if "mmap length" in message or "cannot reshape" in message or isinstance(exc, EOFError):
        return "the file is truncated"
    return message


def _from_npz(path: Path, array: str) -> np.ndarray:
    """Array ``array`` of an .npz archive, or its only array."""
    import zipfile

    try:
        archive = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputFileError(f"{path} is not a readable .npz archive ({first_line(exc)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):  # pragma: no cover - a zip file always loads as an archive
        raise InputFileError(f"{path} is not an .npz archive")
    with archive:
        names = list(archive.files)
        if array in names:
            key = array
        elif len(names) == 1:
            key = names[0]
        else:
            listed = ", ".join(names) if names else "none"
            raise InputFileError(f"{path}: no array {array!r} in this .npz archive (it has {listed})")
        try:
            return np.asarray(archive[key])
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise InputFileError(
                f"{path}: array {key!r} of the .npz archive is unreadable ({_load_problem(exc)})"
            ) from None


def _nchw(loaded: np.ndarray, path: Path) -> np.ndarray:
    """``loaded`` as (N, C, H, W): a (C, H, W) array gets N = 1; other shapes, and values that are not
    booleans, integers or real floats, are an error."""
    if loaded.dtype.kind not in "biuf":
        raise InputFileError(f"{path} holds {loaded.dtype} values, not numbers; expected masks, scores or instance ids")
    if loaded.ndim == 3:
        loaded = loaded[None]
    if loaded.ndim != 4:
        raise InputFileError(f"{path} holds an array of shape {loaded.shape}; expected (N, C, H, W)")
    return loaded
