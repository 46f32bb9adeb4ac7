"""The on-disk layout of a cache: manifest, chunk files, completion records, array encodings.

Light on purpose (numpy and the standard library only): :class:`~sdprior.cache.CacheDataset` reads a
cache through this module, so ``from sdprior import CacheDataset`` stays cheap in every DataLoader
worker. See :mod:`sdprior.cache` for the directory layout.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CacheError

FORMAT = "sdprior-cache"
#: 2: config = {spec, noise, chunk_size, instances, directions}; arrays record their encoding
FORMAT_VERSION = 2

#: array encodings: ``raw`` (stored as returned) and ``packbits`` (0/1 planes packed 8 to a byte along
#: the plane axis with ``np.packbits``, big-endian bit order; unpacked on read)
ENCODINGS = ("raw", "packbits")

#: the order of the arrays a cache may hold (manifests are written with sorted keys)
ARRAY_ORDER = ("sd", "gt", "instances", "directions")

#: what a manifest must hold
MANIFEST_KEYS = ("n_chunks", "chunk_size", "samples", "arrays", "config", "stores")


@dataclass(frozen=True)
class ArrayInfo:
    """One array of a cache: per-sample ``dtype`` and ``shape`` as :class:`CacheDataset` returns them,
    and how it is stored (``encoding``; ``stored_dtype`` / ``stored_shape`` per sample on disk)."""

    dtype: str
    shape: tuple[int, ...]
    encoding: str = "raw"

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise CacheError(f"unknown array encoding {self.encoding!r} (known: {', '.join(ENCODINGS)})")

    @classmethod
    def of(cls, sample: np.ndarray, encoding: str = "raw") -> ArrayInfo:
        """The info of an array whose samples look like ``sample`` (one sample, unencoded)."""
        return cls(str(sample.dtype), tuple(int(v) for v in sample.shape), encoding)

    @property
    def stored_dtype(self) -> str:
        return "uint8" if self.encoding == "packbits" else self.dtype

    @property
    def stored_shape(self) -> tuple[int, ...]:
        if self.encoding == "packbits":
            return (-(-self.shape[0] // 8), *self.shape[1:])
        return self.shape

    def encode(self, batch: np.ndarray) -> np.ndarray:
        """(n, *shape) samples -> (n, *stored_shape) as written to a chunk file."""
        if self.encoding == "packbits":
            return pack_planes(batch)
        return batch

    def decode(self, stored: np.ndarray) -> np.ndarray:
        """One stored sample -> the sample (unpacked planes are a new array; raw ones are returned as is)."""
        if self.encoding == "packbits":
            return unpack_planes(stored, self.shape[0])
        return stored

    def to_dict(self) -> dict[str, Any]:
        return {
            "dtype": self.dtype,
            "shape": list(self.shape),
            "encoding": self.encoding,
            "stored_dtype": self.stored_dtype,
            "stored_shape": list(self.stored_shape),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ArrayInfo:
        return cls(str(data["dtype"]), tuple(int(v) for v in data["shape"]), str(data.get("encoding", "raw")))


_BYTE_LOW_BITS = np.uint64(0x0101010101010101)  # bit 0 of each byte of a 64-bit word


def pack_planes(batch: np.ndarray) -> np.ndarray:
    """(n, C, H, W) 0/1 planes -> (n, ceil(C / 8), H, W) uint8, equal to ``np.packbits(batch, axis=1)``: plane c
    is bit 7 - c % 8 (big-endian) of byte plane c // 8. Only the lowest bit of each value is kept."""
    n, c = batch.shape[:2]
    pixels = int(np.prod(batch.shape[2:], dtype=np.int64))
    if pixels % 8 or batch.dtype.itemsize != 1:
        return np.packbits(np.bitwise_and(batch, 1).astype(np.uint8), axis=1)
    # eight pixels at a time: a 0/1 byte shifted by <= 7 bits stays inside its byte of the 64-bit word;
    # sample by sample, so the planes being combined stay in the CPU cache (10x np.packbits on axis 1)
    words = np.ascontiguousarray(batch).view(np.uint8).reshape(n, c, pixels).view(np.uint64)
    out = np.zeros((n, -(-c // 8), pixels // 8), dtype=np.uint64)
    shifted = np.empty(pixels // 8, dtype=np.uint64)
    for sample in range(n):
        for plane in range(c):
            np.bitwise_and(words[sample, plane], _BYTE_LOW_BITS, out=shifted)
            shifted <<= np.uint64(7 - plane % 8)
            out[sample, plane // 8] |= shifted
    return out.view(np.uint8).reshape(n, -(-c // 8), *batch.shape[2:])


def unpack_planes(packed: np.ndarray, count: int) -> np.ndarray:
    """(ceil(count / 8), H, W) packed planes of one sample -> (count, H, W) uint8 0/1, equal to
    ``np.unpackbits(packed, axis=0, count=count)``; a new array."""
    pixels = int(np.prod(packed.shape[1:], dtype=np.int64))
    if pixels % 8:
        return np.unpackbits(packed, axis=0, count=count)
    words = np.ascontiguousarray(packed).reshape(packed.shape[0], pixels).view(np.uint64)
    out = np.empty((count, pixels // 8), dtype=np.uint64)
    for plane in range(count):
        np.right_shift(words[plane // 8], np.uint64(7 - plane % 8), out=out[plane])
        out[plane] &= _BYTE_LOW_BITS
    return out.view(np.uint8).reshape(count, *packed.shape[1:])


def chunk_array_path(root: Path, name: str, chunk: int) -> Path:
    """``chunks/<name>-<chunk>.npy``: the samples of ``chunk`` of array ``name``."""
    return root / "chunks" / f"{name}-{chunk:05d}.npy"


def chunk_record_path(root: Path, chunk: int) -> Path:
    """``chunks/<chunk>.json``: the completion record of ``chunk`` (written last)."""
    return root / "chunks" / f"{chunk:05d}.json"


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a cache directory (:class:`CacheError` if it is not a cache of this format)."""
    manifest_path = Path(path) / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path} is not an sdprior cache (no manifest.json)") from None
    except (OSError, ValueError) as exc:
        raise CacheError(f"{manifest_path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CacheError(f"{path} is not an sdprior cache")
    check_format_version(path, manifest.get("format_version"))
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        raise CacheError(f"{manifest_path}: manifest lacks {', '.join(missing)}; the cache is damaged")
    return manifest


def check_format_version(path: str | Path, version: object) -> None:
    """:class:`CacheError` (one line, saying to rebuild) unless ``version`` is :data:`FORMAT_VERSION`."""
    if version == FORMAT_VERSION:
        return
    older = isinstance(version, int) and not isinstance(version, bool) and version < FORMAT_VERSION
    by = "an older" if older else "another"
    raise CacheError(
        f"{path}: cache format {version} was written by {by} sdprior; this version reads format {FORMAT_VERSION}: "
        "rebuild the cache (delete the directory, or give another --out, and rerun 'sdprior cache')"
    )


def array_infos(manifest: Mapping[str, Any]) -> dict[str, ArrayInfo]:
    """The manifest's arrays, in :data:`ARRAY_ORDER` (then any other by name)."""
    known = {name: i for i, name in enumerate(ARRAY_ORDER)}
    names = sorted(manifest["arrays"], key=lambda n: (known.get(n, len(known)), n))
    return {name: ArrayInfo.from_dict(manifest["arrays"][name]) for name in names}


def read_record(root: Path, chunk: int) -> dict[str, Any] | None:
    """A chunk's completion record, or ``None`` when it is missing or malformed."""
    try:
        record = json.loads(chunk_record_path(root, chunk).read_text())
    except (OSError, ValueError):
        return None
    arrays = record.get("arrays") if isinstance(record, dict) else None
    if not isinstance(arrays, dict) or not arrays:
        return None
    if not all(
        isinstance(i, dict) and isinstance(i.get("bytes"), int) and isinstance(i.get("sha256"), str)
        for i in arrays.values()
    ):
        return None
    return record


def chunk_done(root: Path, chunk: int, names: Iterable[str] | None = None) -> bool:
    """Cheap completeness check: record present and well-formed, listing ``names`` (default: what it
    lists), and each array file of the recorded size."""
    record = read_record(root, chunk)
    if record is None:
        return False
    arrays: dict[str, Any] = record["arrays"]
    if names is not None and not set(names) <= set(arrays):
        return False
    for name, info in arrays.items():
        array_path = chunk_array_path(root, name, chunk)
        if not array_path.is_file() or array_path.stat().st_size != info["bytes"]:
            return False
    return True
