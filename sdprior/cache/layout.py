"""The on-disk layout of a cache: manifest, chunk files, completion records, array encodings.

Light on purpose (numpy and the standard library only): :class:`~sdprior.cache.CacheDataset` reads a
cache through this module, so ``from sdprior import CacheDataset`` stays cheap in every DataLoader
worker. See :mod:`sdprior.cache` for the directory layout.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CacheError, SdpriorError

if TYPE_CHECKING:
    from .config import CacheConfig

FORMAT = "sdprior-cache"
#: 2: config = {spec, noise, chunk_size, instances, directions}; arrays record their encoding.
#: 3: completion records carry the configuration digest and each array's stored dtype/shape/encoding;
#: the index holds absolute HD-source paths and the sample digest uses the HD maps' content hashes
FORMAT_VERSION = 3

#: array encodings: ``raw`` (stored as returned) and ``packbits`` (0/1 planes packed 8 to a byte along
#: the plane axis with ``np.packbits``, big-endian bit order; unpacked on read)
ENCODINGS = ("raw", "packbits")

#: the order of the arrays a cache may hold (manifests are written with sorted keys)
ARRAY_ORDER = ("sd", "gt", "instances", "directions")

#: what a manifest must hold
MANIFEST_KEYS = ("n_chunks", "chunk_size", "samples", "arrays", "config", "stores", "hd_sources", "samples_sha256")

#: how each array is stored (absent: raw)
ENCODING = {"directions": "packbits"}

#: the lock file and the files of a cache directory
MANIFEST_NAME, INDEX_NAME, CHUNKS_DIR = "manifest.json", "index.parquet", "chunks"
#: the LiDAR recipes of a cache built with ``--lidar`` (see :mod:`sdprior.cache.lidar`)
LIDAR_NAME = "lidar.parquet"
#: the camera records of a cache built with ``--cameras`` (see :mod:`sdprior.cache.cameras`)
CAMERAS_NAME = "cameras.parquet"
#: the SD vectors of a cache built with ``--sd-vectors`` (see :mod:`sdprior.cache.sd_vectors`)
SD_VECTORS_NAME = "sd_vectors.parquet"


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


def expected_arrays(config: CacheConfig, with_hd: bool) -> dict[str, ArrayInfo]:
    """The arrays a cache of ``config`` holds, per sample as :class:`CacheDataset` returns them: ``sd``
    (C, H, W) of the spec's dtype, and with an HD map ``gt`` (3, H, W) uint8, ``instances`` (3, H, W)
    uint16 and ``directions`` (n_direction_classes + 1, H, W) uint8 as configured."""
    from ..classes import N_CLASSES

    spec = config.spec
    height, width = spec.grid.shape
    arrays = {"sd": ArrayInfo(str(spec.dtype), (spec.n_channels, height, width))}
    if with_hd:
        shapes = {
            "gt": ("uint8", N_CLASSES),
            "instances": ("uint16", N_CLASSES),
            "directions": ("uint8", spec.n_direction_classes + 1),
        }
        for name in config.hd_targets:
            dtype, planes = shapes[name]
            arrays[name] = ArrayInfo(dtype, (planes, height, width), ENCODING.get(name, "raw"))
    return arrays


def fingerprint(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a manifest that must match for a cache to be reused or shared (paths may differ)."""
    return {
        "config": manifest["config"],
        "store_sha256": {city: s["sha256"] for city, s in manifest["stores"].items()},
        "hd_sha256": sorted(set(manifest["hd_sources"].values())),
        "samples_sha256": manifest["samples_sha256"],
        "arrays": manifest["arrays"],
    }


def configuration_digest(manifest: Mapping[str, Any]) -> str:
    """sha256 of :func:`fingerprint`: written into every completion record, so a chunk of another
    configuration (or of another sample list, store or HD map) is told apart from one of this cache."""
    text = json.dumps(fingerprint(manifest), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def samples_digest(
    poses: np.ndarray, sample_ids: Sequence[str], cities: Sequence[str | None], hd_digests: Sequence[str | None]
) -> str:
    """sha256 over poses, sample ids, cities and each sample's HD-map content hash (not its path, so a
    moved dataset is the same cache): identifies the sample list of a cache."""
    digest = hashlib.sha256(np.ascontiguousarray(poses, dtype=np.float64).tobytes())
    digest.update(json.dumps([list(sample_ids), list(cities), list(hd_digests)]).encode("utf-8"))
    return digest.hexdigest()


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
    return root / CHUNKS_DIR / f"{name}-{chunk:05d}.npy"


def chunk_record_path(root: Path, chunk: int) -> Path:
    """``chunks/<chunk>.json``: the completion record of ``chunk`` (written last)."""
    return root / CHUNKS_DIR / f"{chunk:05d}.json"


def chunk_count(manifest: Mapping[str, Any], chunk: int) -> int:
    """Samples in chunk ``chunk`` (the last one may hold fewer than ``chunk_size``)."""
    size = int(manifest["chunk_size"])
    return min(size, int(manifest["samples"]) - chunk * size)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a cache directory, checked to be whole and consistent with its own configuration
    (:class:`CacheError`, one line, if it is missing, unreadable, of another format or damaged)."""
    manifest_path = Path(path) / MANIFEST_NAME
    if Path(path).is_file():
        raise CacheError(f"{path} is a file, not an sdprior cache (a cache is a directory)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        if not Path(path).exists():
            raise CacheError(f"{path} does not exist (no sdprior cache there)") from None
        raise CacheError(f"{path} is not an sdprior cache (no manifest.json)") from None
    except (OSError, ValueError) as exc:
        raise CacheError(f"{manifest_path}: unreadable manifest ({type(exc).__name__}); the cache is damaged") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CacheError(f"{path} is not an sdprior cache (manifest.json is not a cache manifest)")
    check_format_version(path, manifest.get("format_version"))
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        raise CacheError(f"{manifest_path}: manifest lacks {', '.join(missing)}; the cache is damaged")
    problem = manifest_problem(manifest)
    if problem:
        raise CacheError(f"{manifest_path}: {problem}; the cache is damaged (delete it and rebuild)")
    return manifest


def manifest_problem(manifest: Mapping[str, Any]) -> str | None:
    """Why a manifest disagrees with itself (its arrays, chunk count or chunk size with its
    configuration), or ``None``."""
    from .config import CacheConfig

    try:
        config = CacheConfig.from_dict(manifest["config"])
        arrays = array_infos(manifest)
        stores = manifest["stores"]
        samples, chunk_size, n_chunks = manifest["samples"], manifest["chunk_size"], manifest["n_chunks"]
        hd_sources = manifest["hd_sources"]
        if not (isinstance(stores, dict) and stores and all(isinstance(s.get("sha256"), str) for s in stores.values())):
            return "its stores are malformed"
        if not isinstance(hd_sources, dict):
            return "its hd_sources are malformed"
    except (SdpriorError, KeyError, TypeError, ValueError, AttributeError) as exc:
        return f"malformed configuration ({type(exc).__name__}: {exc})".splitlines()[0]
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (samples, chunk_size, n_chunks)):
        return "samples, chunk_size and n_chunks must be integers"
    if chunk_size != config.chunk_size:
        return f"chunk_size {chunk_size} differs from its configuration's {config.chunk_size}"
    if samples < 1 or n_chunks != -(-samples // chunk_size):
        return f"{n_chunks} chunks cannot hold {samples} samples of {chunk_size}"
    expected = expected_arrays(config, with_hd=bool(hd_sources))
    if arrays != expected:
        differ = sorted(set(arrays) ^ set(expected) | {n for n in arrays if n in expected and arrays[n] != expected[n]})
        return f"its arrays ({', '.join(differ)}) disagree with its configuration"
    return None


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


def make_record(chunk: int, count: int, config_sha256: str, arrays: Mapping[str, Any]) -> dict[str, Any]:
    """A chunk's completion record: ``arrays`` maps each name to ``{"sha256", "bytes", "dtype",
    "shape", "encoding"}`` of its file (stored dtype and per-sample shape)."""
    return {"chunk": chunk, "count": count, "config_sha256": config_sha256, "arrays": dict(arrays)}


def read_record(root: Path, chunk: int) -> dict[str, Any] | None:
    """A chunk's completion record, or ``None`` when it is missing or malformed."""
    try:
        record = json.loads(chunk_record_path(root, chunk).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("chunk") != chunk:
        return None
    arrays = record.get("arrays")
    if not isinstance(arrays, dict) or not arrays or not isinstance(record.get("count"), int):
        return None
    if not isinstance(record.get("config_sha256"), str):
        return None
    if not all(
        isinstance(i, dict)
        and isinstance(i.get("bytes"), int)
        and isinstance(i.get("sha256"), str)
        and isinstance(i.get("dtype"), str)
        and isinstance(i.get("shape"), list)
        and isinstance(i.get("encoding"), str)
        for i in arrays.values()
    ):
        return None
    return record


def chunk_done(root: Path, chunk: int, names: Iterable[str] | None = None, config_sha256: str | None = None) -> bool:
    """Cheap completeness check (no hashing; :func:`sdprior.cache.verify_cache` does the full one):
    record present and well-formed, of the configuration ``config_sha256`` (when given), listing
    ``names`` (default: what it lists), and each array file of the recorded size."""
    record = read_record(root, chunk)
    if record is None or (config_sha256 is not None and record["config_sha256"] != config_sha256):
        return False
    arrays: dict[str, Any] = record["arrays"]
    if names is not None and not set(names) <= set(arrays):
        return False
    for name, info in arrays.items():
        array_path = chunk_array_path(root, name, chunk)
        if not array_path.is_file() or array_path.stat().st_size != info["bytes"]:
            return False
    return True
