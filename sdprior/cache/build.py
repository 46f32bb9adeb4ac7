"""Build training caches (see :mod:`sdprior.cache` for the layout; :mod:`.verify` checks them).

A build checks everything it can before it writes anything (sample count, stores and HD maps of the
samples' cities and covering them, disk and memory), then takes the directory's locks (see
:mod:`.lock`): one configuration owns a cache; writers of that configuration share its chunks. Every
existing chunk is verified in full (sizes, sha256, stored dtype and shape, configuration digest), so a
rerun rebuilds exactly the chunks that are missing or damaged.

Heavy dependencies (pyarrow, OpenCV, tqdm, the map readers) are imported inside the functions that use
them, so importing :mod:`sdprior.cache` stays cheap.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import multiprocessing
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from .. import __version__
from ..atomicio import atomic_path, check_writable, write_bytes_atomic, write_json_atomic
from ..classes import CLASSES
from ..errors import CacheError, ConfigError, InputFileError, first_line
from ..grid import positive_int
from ..poses.poseset import PoseSet
from .config import CacheConfig
from .layout import (
    CHUNKS_DIR,
    ENCODING,
    FORMAT,
    FORMAT_VERSION,
    INDEX_NAME,
    MANIFEST_NAME,
    ArrayInfo,
    check_format_version,
    chunk_array_path,
    chunk_record_path,
    configuration_digest,
    expected_arrays,
    fingerprint,
    make_record,
    manifest_problem,
    read_manifest,
    samples_digest,
)
from .lock import CacheLock, remove_temporaries
from .resources import DEFAULT_MAX_SAMPLES, MEMORY_FACTOR, check_disk, check_memory, check_sample_count, format_bytes
from .samples import CacheSamples
from .verify import check_chunk, index_problem

if TYPE_CHECKING:
    from ..hdmap.model import HDMap
    from ..store import SDMap

#: instance ids are stored as uint16: at most this many instances of one class in one patch
MAX_INSTANCES = int(np.iinfo(np.uint16).max)

#: HD targets are drawn this many samples at a time (direction masks are 37 planes per sample)
HD_BATCH = 64

#: bytes of an .npy header (np.save pads it to 64-byte blocks; 128 for every cache array)
NPY_HEADER_BYTES = 128


class BuildSummary(TypedDict):
    """What :func:`build_cache` did."""

    chunks: int  # chunks of the whole cache
    built: int  # chunks of this shard built now
    skipped: int  # chunks of this shard found complete and intact (some maybe built by another writer)
    shard: str  # "i/n"
    samples: int


def hd_source_digest(source: str | Path) -> str:
    """sha256 identifying an HD map source: the JSON file, or an AV2 log's map archive."""
    from ..hdmap.av2 import find_archive
    from ..store import file_sha256

    path = Path(source)
    if path.is_dir():
        path = find_archive(path)[0]
    if not path.is_file():
        raise InputFileError(f"HD map not found: {source}")
    return file_sha256(path)


# ----------------------------------------------------------------------------------------------------
# maps: each process loads every store / HD map it needs once

_SD_MAPS: dict[str, SDMap] = {}
_HD_MAPS: dict[str, HDMap] = {}


def _sdmap(path: str) -> SDMap:
    if path not in _SD_MAPS:
        from ..store import load_sdmap

        _SD_MAPS[path] = load_sdmap(path)
    return _SD_MAPS[path]


def _hdmap(source: str) -> HDMap:
    if source not in _HD_MAPS:
        from ..hdmap import load_hdmap

        _HD_MAPS[source] = load_hdmap(source)
    return _HD_MAPS[source]


# ----------------------------------------------------------------------------------------------------
# rendering one chunk


@dataclass
class _Job:
    """What a worker needs to build any chunk (picklable)."""

    out: str
    poses: np.ndarray
    sample_ids: list[str]
    cities: list[str | None]
    hd_sources: list[str | None]
    stores: dict[str, str]
    config: CacheConfig
    arrays: dict[str, ArrayInfo] = field(default_factory=dict)
    config_sha256: str = ""  # set once the manifest is known
    locked: bool = True  # whether the cache directory has locks (False on filesystems without)

    def count(self, chunk: int) -> int:
        size = self.config.chunk_size
        return min(size, len(self.poses) - chunk * size)


def _sd_rasters(sdmap: SDMap, poses: np.ndarray, indices: np.ndarray, config: CacheConfig) -> np.ndarray:
    """(n, C, H, W) SD priors of ``poses`` (global sample ``indices`` seed their noise)."""
    from ..raster.sd import rasterize

    return rasterize(sdmap, poses, sample_indices=indices, spec=config.spec, noise=config.noise)


def _hd_rasters(
    hdmap: HDMap, poses: np.ndarray, sample_ids: Sequence[str], config: CacheConfig
) -> dict[str, np.ndarray]:
    """The HD targets of ``poses``: ``gt`` (n, 3, H, W) uint8, and as configured ``instances``
    (n, 3, H, W) uint16 and ``directions`` (n, n_direction_classes + 1, H, W) uint8 0/1 (unpacked)."""
    from ..raster.hd import rasterize_hdmap

    result = rasterize_hdmap(hdmap, poses, instances=config.instances, directions=config.directions, spec=config.spec)
    out = {"gt": result.semantic}
    if result.instances is not None:
        out["instances"] = instance_ids_uint16(result.instances, sample_ids)
    if result.directions is not None:
        out["directions"] = result.directions
    return out


def instance_ids_uint16(instances: np.ndarray, sample_ids: Sequence[str]) -> np.ndarray:
    """(n, 3, H, W) instance ids as uint16; :class:`CacheError` naming the sample and class when one
    patch has more than :data:`MAX_INSTANCES` instances of a class."""
    if instances.size:
        peak = instances.reshape(*instances.shape[:2], -1).max(axis=2)
        over = np.argwhere(peak > MAX_INSTANCES)
        if len(over):
            row, label = (int(v) for v in over[0])
            raise CacheError(
                f"sample {sample_ids[row]!r} has {int(peak[row, label]):,} {CLASSES[label]} instances in one patch; "
                f"the cache stores instance ids as uint16 (at most {MAX_INSTANCES:,} per class)"
            )
        if instances.min() < 0:
            raise CacheError("negative instance ids cannot be stored as uint16")
    return instances.astype(np.uint16)


def _render(job: _Job, lo: int, hi: int, encode: bool = True) -> dict[str, np.ndarray]:
    """Arrays of samples ``lo..hi-1``: stored form (``encode``) or as :class:`CacheDataset` returns them.
    Far-pose warnings are silenced: the build warned once, before it started."""
    from ..raster.poses import FarPoseWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FarPoseWarning)
        return _render_quietly(job, lo, hi, encode)


def _render_quietly(job: _Job, lo: int, hi: int, encode: bool) -> dict[str, np.ndarray]:
    config = job.config
    groups: dict[tuple[str, str | None], list[int]] = {}
    for i in range(lo, hi):
        groups.setdefault((_store_key(job.stores, job.cities[i]), job.hd_sources[i]), []).append(i)
    arrays: dict[str, np.ndarray] = {}

    def put(name: str, rows: np.ndarray, part: np.ndarray) -> None:
        if encode:
            part = ArrayInfo.of(part[0], ENCODING.get(name, "raw")).encode(part)
        if name not in arrays and len(rows) == hi - lo:  # one part holds the whole chunk (the usual case)
            arrays[name] = part
            return
        if name not in arrays:
            arrays[name] = np.zeros((hi - lo, *part.shape[1:]), dtype=part.dtype)
        if rows[-1] - rows[0] == len(rows) - 1:  # consecutive rows: a slice, not a gather
            arrays[name][rows[0] - lo : rows[-1] - lo + 1] = part
        else:
            arrays[name][rows - lo] = part

    for (store_key, hd_source), group in groups.items():
        rows = np.asarray(group, dtype=np.int64)
        put("sd", rows, _sd_rasters(_sdmap(job.stores[store_key]), job.poses[rows], rows, config))
        if hd_source is None:
            continue
        for start in range(0, len(rows), HD_BATCH):
            batch = rows[start : start + HD_BATCH]
            ids = [job.sample_ids[i] for i in batch]
            for name, part in _hd_rasters(_hdmap(hd_source), job.poses[batch], ids, config).items():
                put(name, batch, part)
    return arrays


def _store_key(stores: Mapping[str, str], city: str | None) -> str:
    if city is not None and city in stores:
        return city
    return next(iter(stores))  # single store serving samples of unknown city (checked in build_cache)


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def _chunk_good(job: _Job, chunk: int) -> bool:
    """The full check of :func:`~sdprior.cache.verify.check_chunk` (hashes every array file)."""
    missing, problems = check_chunk(Path(job.out), chunk, job.arrays, job.count(chunk), job.config_sha256)
    return not missing and not problems


def _build_one(job: _Job, chunk: int) -> None:
    """Render chunk ``chunk`` and write it: old record removed first, arrays atomically, record last.
    The caller holds the chunk's lock."""
    out = Path(job.out)
    chunk_record_path(out, chunk).unlink(missing_ok=True)  # a damaged chunk never looks complete meanwhile
    remove_temporaries(out / CHUNKS_DIR, {chunk})  # what a killed writer of this chunk left
    lo = chunk * job.config.chunk_size
    arrays = _render(job, lo, lo + job.count(chunk))
    entries: dict[str, Any] = {}
    for name, info in job.arrays.items():
        array = arrays[name]
        if array.shape[1:] != info.stored_shape or str(array.dtype) != info.stored_dtype:  # never expected
            raise CacheError(f"chunk {chunk}: array {name} came out {array.shape} {array.dtype}, not as planned")
        data = _npy_bytes(array)
        write_bytes_atomic(chunk_array_path(out, name, chunk), data)
        entries[name] = {
            "sha256": hashlib.sha256(data).hexdigest(),
            "bytes": len(data),
            "dtype": info.stored_dtype,
            "shape": [len(array), *info.stored_shape],
            "encoding": info.encoding,
        }
    write_json_atomic(chunk_record_path(out, chunk), make_record(chunk, len(arrays["sd"]), job.config_sha256, entries))


def _ensure_chunk(job: _Job, lock: CacheLock, chunk: int, wait: bool) -> str:
    """Make chunk ``chunk`` complete under its lock: ``"ok"`` (it was), ``"built"``, or ``"busy"``
    (another writer holds it; only when not ``wait``)."""
    if wait:
        lock.wait_chunk(chunk)
    elif not lock.try_chunk(chunk):
        return "busy"
    try:
        if _chunk_good(job, chunk):
            return "ok"
        _build_one(job, chunk)
        return "built"
    finally:
        lock.release_chunk(chunk)


def _check_only(job: _Job, lock: CacheLock, chunk: int) -> str:
    """``"ok"``, ``"bad"`` (to build) or ``"busy"`` (another writer holds it) for chunk ``chunk``."""
    if not lock.try_chunk(chunk):
        return "busy"
    try:
        return "ok" if _chunk_good(job, chunk) else "bad"
    finally:
        lock.release_chunk(chunk)


_WORKER_JOB: _Job | None = None
_WORKER_LOCK: CacheLock | None = None


def _init_worker(job: _Job) -> None:
    global _WORKER_JOB, _WORKER_LOCK
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)  # parallelism comes from the worker processes
    for path in set(job.stores.values()):
        _sdmap(path)
    for source in {s for s in job.hd_sources if s is not None}:
        _hdmap(source)
    _WORKER_JOB = job
    _WORKER_LOCK = CacheLock.attach(job.out, job.locked)


def _worker_build(chunk: int) -> tuple[int, str]:
    assert _WORKER_JOB is not None and _WORKER_LOCK is not None
    return chunk, _ensure_chunk(_WORKER_JOB, _WORKER_LOCK, chunk, wait=False)


# ----------------------------------------------------------------------------------------------------


def _bar_disabled(progress: bool | None) -> bool | None:
    """tqdm's ``disable``: ``None`` (auto) hides the bar when stderr is not a terminal."""
    return None if progress is None else not progress


def _differences(old: object, new: object, prefix: str = "") -> list[str]:
    """Dotted names of the entries that differ (``config.spec.resolution``), the leaves of nested dicts."""
    if isinstance(old, dict) and isinstance(new, dict):
        found: list[str] = []
        for key in list(new) + [k for k in old if k not in new]:
            found += _differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return found
    return [] if old == new else [prefix.rstrip(".")]


def check_cache_target(out: str | Path) -> Path:
    """Before any work: ``out`` can become (or already is) a cache directory. :class:`CacheError` for a
    file or a directory holding anything but a cache; :class:`~sdprior.errors.OutputError` when it
    cannot be created. Writes nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CacheError(f"{out} is a file; the cache is a directory (give a new or empty --out)")
    if out.is_dir() and not (out / MANIFEST_NAME).exists() and not all(_cache_entry(p) for p in out.iterdir()):
        raise CacheError(f"{out} exists and is not an sdprior cache; choose an empty or new directory")
    check_writable(out / MANIFEST_NAME)
    return out


def build_cache(
    out: str | Path,
    samples: PoseSet | CacheSamples,
    stores: Mapping[str | None, str | Path],
    config: CacheConfig | None = None,
    hd_sources: Sequence[str | Path | None] | None = None,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    progress: bool | None = None,
    max_samples: int | None = DEFAULT_MAX_SAMPLES,
    max_disk_gb: float | None = None,
    max_memory_gb: float | None = None,
    selection: Mapping[str, Any] | None = None,
) -> BuildSummary:
    """Rasterise every sample into the cache directory ``out``; resumable and self-repairing (rerun it).

    ``samples``: a :class:`PoseSet`, or :class:`CacheSamples` (then its HD sources and selection are used
    unless ``hd_sources`` / ``selection`` is given). ``selection`` (JSON-ready) says how the samples were
    chosen (a nuScenes split and its scenes, a scene list...); the manifest records it as ``selection``.
    It is a record, not configuration: the samples themselves (their digest) decide whether a cache is
    of this configuration, and a build without a selection keeps the one an existing manifest records. ``stores`` maps a city name to its SD-map store (a single store may serve
    samples of unknown city). ``config`` (default :class:`CacheConfig`\\ ()) says what is drawn.
    ``hd_sources``: per sample, the HD map (nuScenes map-expansion JSON or AV2 log directory) of its
    targets: ``gt``, and ``instances`` / ``directions`` when ``config`` asks for them; ``None``: SD
    priors only. ``workers`` processes render chunks in parallel. ``shard=(i, n)``: build only chunks
    ``c`` with ``c % n == i`` (a cluster job array builds one cache together).

    Before anything is written (:class:`CacheError` / :class:`ConfigError`, nothing created): the
    samples' stores and HD maps must be of their city and cover them; more than ``max_samples``
    samples (``None``: no limit) are refused, and so is a job whose estimated disk use exceeds
    ``max_disk_gb`` (default: the free space of ``out``'s filesystem, less a margin) or whose memory
    exceeds ``max_memory_gb`` (default: the available memory).

    A cache belongs to one configuration: a build of another (spec, noise, chunk size, targets, stores,
    HD maps or samples) is refused at once, even while the first is running. Concurrent builds of the
    same configuration (the same command twice, or shards) share the work chunk by chunk and each
    returns once all of its chunks are complete. Existing chunks are verified in full; missing or
    damaged ones are rebuilt.
    """
    config = CacheConfig() if config is None else config
    if isinstance(samples, CacheSamples):
        hd_sources = samples.hd_sources if hd_sources is None else hd_sources
        selection = samples.selection if selection is None else selection
        samples = samples.samples
    workers = positive_int("workers", workers)
    i_shard, n_shard = check_shard(shard)
    out = check_cache_target(out)
    if len(samples) == 0:
        raise CacheError("no samples to cache")
    check_sample_count(len(samples), max_samples)
    store_paths = _resolve_stores(samples, stores)
    with_hd = hd_sources is not None
    hd_list: list[str | None] = [None] * len(samples)
    if hd_sources is not None:
        hd_list = [str(Path(s).absolute()) if s is not None else None for s in hd_sources]
    if len(hd_list) != len(samples):
        raise CacheError(f"{len(hd_list)} HD map sources for {len(samples)} samples")
    if with_hd and None in hd_list:
        missing = samples.sample_ids[hd_list.index(None)]
        raise CacheError(f"sample {missing!r} has no HD map source")
    if not with_hd and (config.instances or config.directions):
        raise ConfigError("instance and direction targets are drawn from an HD map; give an HD map source (hdmap)")

    arrays = expected_arrays(config, with_hd)
    n_chunks = -(-len(samples) // config.chunk_size)
    mine = list(iter_chunk_ids(n_chunks, (i_shard, n_shard)))
    _check_resources(out, arrays, len(samples), config, mine, workers, max_disk_gb, max_memory_gb)
    hd_digests = {src: hd_source_digest(src) for src in sorted({s for s in hd_list if s is not None})}
    _check_coverage(samples, hd_list, store_paths, config)

    job = _Job(str(out), samples.poses, list(samples.sample_ids), list(samples.cities), hd_list, store_paths, config)
    probe = _render(job, 0, 1, encode=False)
    probed = {name: ArrayInfo.of(a[0], ENCODING.get(name, "raw")) for name, a in probe.items()}
    if probed != arrays:  # never expected: the renderers and expected_arrays disagree
        raise CacheError(f"the first sample's arrays {probed} are not the planned {arrays}")
    job.arrays = arrays
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tool": f"sdprior {__version__}",
        "config": config.to_dict(),
        "stores": {
            city: {"path": str(Path(p).resolve()), "sha256": _sdmap(p).sha256} for city, p in store_paths.items()
        },
        "hd_sources": hd_digests,
        "samples": len(samples),
        "samples_sha256": samples_digest(
            samples.poses, samples.sample_ids, samples.cities, [hd_digests[s] if s else None for s in hd_list]
        ),
        "chunk_size": config.chunk_size,
        "n_chunks": n_chunks,
        "arrays": {name: info.to_dict() for name, info in arrays.items()},
        "selection": None if selection is None else dict(selection),
    }
    manifest = json.loads(json.dumps(manifest))  # as it reads back (lists, not tuples)
    job.config_sha256 = configuration_digest(manifest)

    existed = out.exists()
    lock = CacheLock.acquire(out)
    job.locked = lock.locked
    written = False
    try:
        try:
            _check_or_write_manifest(out, manifest, samples, hd_list)
            written = True
        finally:
            lock.release_manifest()
        built, ok = _run(job, lock, mine, workers, f"caching {out.name}", progress)
    finally:
        last = lock.close()
        if last and not existed and not written:  # refused before the cache began: leave nothing
            for directory in (out / CHUNKS_DIR, out):
                with contextlib.suppress(OSError):
                    directory.rmdir()
    return {
        "chunks": n_chunks,
        "built": built,
        "skipped": ok,
        "shard": f"{i_shard}/{n_shard}",
        "samples": len(samples),
    }


def check_shard(shard: object) -> tuple[int, int]:
    """``(i, n)`` or ``"i/n"`` with 0 <= i < n, else :class:`ConfigError` naming ``shard``."""
    if isinstance(shard, str):
        parts: object = shard.split("/")
    else:
        parts = shard
    try:
        i_shard, n_shard = (int(v) for v in parts)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ConfigError(f"shard must be i/n with 0 <= i < n, e.g. 0/4; got {shard!r}") from None
    if not (n_shard >= 1 and 0 <= i_shard < n_shard):
        raise ConfigError(f"shard must be i/n with 0 <= i < n; got {i_shard}/{n_shard}")
    return i_shard, n_shard


def _check_resources(
    out: Path,
    arrays: Mapping[str, ArrayInfo],
    n_samples: int,
    config: CacheConfig,
    mine: Sequence[int],
    workers: int,
    max_disk_gb: float | None,
    max_memory_gb: float | None,
) -> None:
    """Disk for the chunks of ``mine`` not yet written (existing files of the right size count as
    written) and memory for ``workers`` chunks at a time, against the limits."""
    stored = {
        name: int(np.prod(info.stored_shape)) * np.dtype(info.stored_dtype).itemsize for name, info in arrays.items()
    }
    per_sample = sum(stored.values())
    size = config.chunk_size
    remaining, needed = 0, 0
    for chunk in mine:
        count = min(size, n_samples - chunk * size)
        missing = [
            name
            for name in arrays
            if not _has_size(chunk_array_path(out, name, chunk), NPY_HEADER_BYTES + count * stored[name])
        ]
        if missing:
            remaining += count
            needed += sum(NPY_HEADER_BYTES + count * stored[name] for name in missing)
    if remaining:
        check_disk(out, needed, f"{remaining:,} samples x {format_bytes(per_sample)}", max_disk_gb)
    raw = sum(int(np.prod(info.shape)) * np.dtype(info.dtype).itemsize for name, info in arrays.items() if name != "sd")
    at_once = max(1, min(workers, len(mine)))
    per_chunk = MEMORY_FACTOR * min(size, n_samples) * per_sample + 2 * min(size, HD_BATCH) * raw
    check_memory(
        int(at_once * per_chunk),
        f"{at_once} {'processes' if at_once > 1 else 'process'} x chunks of {min(size, n_samples):,} samples x {format_bytes(per_sample)}",
        max_memory_gb,
    )


def _has_size(path: Path, size: int) -> bool:
    try:
        return path.stat().st_size == size
    except OSError:
        return False


def _check_coverage(
    samples: PoseSet, hd_list: Sequence[str | None], stores: Mapping[str, str], config: CacheConfig
) -> None:
    from .coverage import check_hd_coverage, check_sd_coverage

    keys = [_store_key(stores, city) for city in samples.cities]
    check_sd_coverage(samples.poses, keys, stores, _sdmap, config.spec)
    check_hd_coverage(samples.poses, samples.cities, samples.sample_ids, hd_list, _hdmap, config.spec)


def _run(
    job: _Job, lock: CacheLock, mine: list[int], workers: int, desc: str, progress: bool | None
) -> tuple[int, int]:
    """Make every chunk of ``mine`` complete: in this process or in ``workers`` spawned processes, each
    under its lock; chunks another writer holds are waited for at the end. Returns (built, ok)."""
    from tqdm import tqdm

    counts = {"built": 0, "ok": 0}
    bar = tqdm(total=len(mine), desc=desc, unit=" chunks", disable=_bar_disabled(progress))
    busy: list[int] = []

    def done(chunk: int, outcome: str) -> None:
        if outcome == "busy":
            busy.append(chunk)
        else:
            counts[outcome] += 1
            bar.update()

    try:
        todo = mine
        if workers > 1 and len(mine) > 1:  # check here, in threads (hashing frees the GIL); draw in workers
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(workers) as threads:
                found = list(threads.map(lambda chunk: _check_only(job, lock, chunk), mine))
            todo = []
            for chunk, outcome in zip(mine, found):
                if outcome == "bad":
                    todo.append(chunk)
                else:
                    done(chunk, outcome)
        if workers <= 1 or len(todo) <= 1:
            for chunk in todo:
                done(chunk, _ensure_chunk(job, lock, chunk, wait=False))
        else:
            # spawn, not fork: OpenCV's thread pool deadlocks in a forked child once the parent has used
            # it. Each worker loads its stores / HD maps once, in its initializer.
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(job,)) as pool:
                for chunk, outcome in pool.imap_unordered(_worker_build, todo):
                    done(chunk, outcome)
        waiting, busy[:] = list(busy), []
        for chunk in waiting:  # held by another writer: wait for it, then check (and build if it died)
            done(chunk, _ensure_chunk(job, lock, chunk, wait=True))
    finally:
        bar.close()
    return counts["built"], counts["ok"]


def _resolve_stores(samples: PoseSet, stores: Mapping[str | None, str | Path]) -> dict[str, str]:
    """City -> store path, checking every sample's city has a store of that city."""
    from ..store import read_store_metadata

    if not stores:
        raise CacheError("no SD-map store given")
    resolved: dict[str, str] = {}
    for key, path in stores.items():
        if not Path(path).is_file():
            raise InputFileError(f"SD-map store not found: {path}")
        store_city = read_store_metadata(path).get("city")
        if key is not None and store_city is not None and key != store_city:
            raise CacheError(f"store {path} is for city {store_city!r}, not {key!r}")
        resolved[store_city or key or "unknown"] = str(path)
    for sid, city in zip(samples.sample_ids, samples.cities):
        if city is None:
            if len(resolved) > 1:
                raise CacheError(f"sample {sid!r} has no city and several stores are given")
        elif city not in resolved:
            if len(resolved) == 1 and "unknown" in resolved:
                continue
            raise CacheError(
                f"sample {sid!r} is in {city!r} but no store of that city was given (stores: {', '.join(resolved)})"
            )
    return resolved


def _unreadable(out: Path, why: str) -> CacheError:
    return CacheError(f"{out} holds an unreadable manifest ({why}); remove the directory or use another --out")


def _check_or_write_manifest(
    out: Path, manifest: dict[str, Any], samples: PoseSet, hd_sources: list[str | None]
) -> None:
    """Under the manifest lock: an existing manifest must be of this configuration (then a missing or
    damaged index is rewritten, and paths that moved are updated); else write index and manifest."""
    remove_temporaries(out)  # of index / manifest writes a killed writer left (only we write them now)
    path = out / MANIFEST_NAME
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise _unreadable(out, type(exc).__name__) from None
        if not isinstance(existing, dict) or existing.get("format") != FORMAT:
            raise CacheError(f"{out} is not an sdprior cache (its manifest.json is not a cache manifest)")
        check_format_version(out, existing.get("format_version"))
        try:
            old = fingerprint(existing)
        except (KeyError, TypeError, AttributeError) as exc:
            raise _unreadable(out, f"no {exc}" if isinstance(exc, KeyError) else type(exc).__name__) from None
        differ = _differences(old, fingerprint(manifest))
        if differ:
            raise CacheError(
                f"{out} holds a cache of another configuration ({', '.join(differ)} differ); "
                "use another --out or delete it"
            )
        problem = manifest_problem(existing)
        if problem:
            raise _unreadable(out, problem)
        if manifest.get("selection") is None and existing.get("selection") is not None:
            manifest["selection"] = existing["selection"]  # a library build of the same samples loses no record
        if existing == manifest and index_problem(out, manifest) is None:
            return
    (out / CHUNKS_DIR).mkdir(parents=True, exist_ok=True)
    _write_index(out, samples, hd_sources, manifest["chunk_size"])
    write_json_atomic(path, manifest)


def _write_index(out: Path, samples: PoseSet, hd_sources: list[str | None], chunk_size: int) -> None:
    """``index.parquet``: one row per sample (index, sample_id, city, x, y, yaw_deg, hd_source, chunk, offset)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(samples)
    rows = np.arange(n, dtype=np.int64)
    index = pa.table(
        {
            "index": pa.array(rows),
            "sample_id": pa.array(samples.sample_ids, pa.string()),
            "city": pa.array(samples.cities, pa.string()),
            "x": pa.array(samples.poses[:, 0]),
            "y": pa.array(samples.poses[:, 1]),
            "yaw_deg": pa.array(samples.poses[:, 2]),
            "hd_source": pa.array(hd_sources, pa.string()),
            "chunk": pa.array(rows // chunk_size),
            "offset": pa.array(rows % chunk_size),
        }
    )
    with atomic_path(out / INDEX_NAME, suffix=".parquet") as tmp:
        pq.write_table(index, tmp)


def _cache_entry(path: Path) -> bool:
    """True for what a cache directory may hold before its manifest exists (another shard starting)."""
    return path.name in (CHUNKS_DIR, INDEX_NAME) or path.name.startswith(".")


def repair_cache(
    path: str | Path,
    workers: int = 1,
    progress: bool | None = None,
    max_disk_gb: float | None = None,
    max_memory_gb: float | None = None,
) -> BuildSummary:
    """Rebuild the missing and damaged chunks of a cache from what its manifest and index record (the
    stores, HD maps, samples and configuration it was built with): :func:`build_cache` with those.
    :class:`CacheError` when the manifest or index is unreadable or a recorded map is gone or changed."""
    import pyarrow.parquet as pq

    root = Path(path)
    manifest = read_manifest(root)
    problem = index_problem(root, manifest)
    if problem:
        raise CacheError(f"{root}: {problem}; rerun the build command to rewrite it")
    index = pq.read_table(root / INDEX_NAME)
    samples = PoseSet(
        np.column_stack([index.column(c).to_numpy() for c in ("x", "y", "yaw_deg")]),
        index.column("city").to_pylist(),
        index.column("sample_id").to_pylist(),
    )
    hd = index.column("hd_source").to_pylist()
    stores = {(None if city == "unknown" else city): info["path"] for city, info in manifest["stores"].items()}
    try:
        return build_cache(
            root,
            samples,
            stores,
            CacheConfig.from_dict(manifest["config"]),
            hd_sources=hd if manifest["hd_sources"] else None,
            workers=workers,
            progress=progress,
            max_samples=None,
            max_disk_gb=max_disk_gb,
            max_memory_gb=max_memory_gb,
            selection=manifest.get("selection"),
        )
    except CacheError as exc:
        if "another configuration" in str(exc):
            raise CacheError(
                f"{root}: a store or HD map it records has changed since it was built; rerun the build command"
            ) from None
        raise
    except InputFileError as exc:
        raise InputFileError(f"{root}: cannot repair: {first_line(exc)}") from None


def iter_chunk_ids(n_chunks: int, shard: tuple[int, int]) -> Iterable[int]:
    """Chunks of shard ``(i, n)``: those with ``chunk % n == i``."""
    return range(shard[0], n_chunks, shard[1])
