"""Build and verify training caches (see :mod:`sdprior.cache` for the layout).

Heavy dependencies (pyarrow, OpenCV, tqdm, the map readers) are imported inside the functions that use
them, so importing :mod:`sdprior.cache` stays cheap.
"""

from __future__ import annotations

import hashlib
import io
import multiprocessing
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from .. import __version__
from ..atomicio import atomic_path, write_bytes_atomic, write_json_atomic
from ..classes import CLASSES
from ..errors import CacheError, ConfigError, InputFileError
from ..grid import positive_int
from ..poses.poseset import PoseSet
from .config import CacheConfig
from .layout import (
    FORMAT,
    FORMAT_VERSION,
    ArrayInfo,
    array_infos,
    check_format_version,
    chunk_array_path,
    chunk_done,
    chunk_record_path,
    read_manifest,
    read_record,
)
from .samples import CacheSamples

if TYPE_CHECKING:
    from ..hdmap.model import HDMap
    from ..store import SDMap

#: how each array is stored (absent: raw)
ENCODING = {"directions": "packbits"}

#: instance ids are stored as uint16: at most this many instances of one class in one patch
MAX_INSTANCES = int(np.iinfo(np.uint16).max)

#: HD targets are drawn this many samples at a time (direction masks are 37 planes per sample)
HD_BATCH = 64


class BuildSummary(TypedDict):
    """What :func:`build_cache` did."""

    chunks: int  # chunks of the whole cache
    built: int  # chunks of this shard built now
    skipped: int  # chunks of this shard already complete
    shard: str  # "i/n"
    samples: int


class ChunkProblem(TypedDict):
    chunk: int
    array: str | None
    problem: str


class VerifyReport(TypedDict):
    """What :func:`verify_cache` found."""

    chunks: int
    ok: int
    missing: list[int]
    corrupt: list[ChunkProblem]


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


def samples_digest(samples: PoseSet, hd_sources: Sequence[str | None]) -> str:
    """sha256 over poses, sample ids, cities and HD sources: identifies the sample list of a cache."""
    import json

    digest = hashlib.sha256(np.ascontiguousarray(samples.poses).tobytes())
    digest.update(json.dumps([samples.sample_ids, samples.cities, list(hd_sources)]).encode("utf-8"))
    return digest.hexdigest()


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
    arrays: dict[str, ArrayInfo] = field(default_factory=dict)  # set once the probe has run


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
    """Arrays of samples ``lo..hi-1``: stored form (``encode``) or as :class:`CacheDataset` returns them."""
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


def _build_one(job: _Job, chunk: int) -> int:
    """Render chunk ``chunk``, write its arrays atomically, then its completion record."""
    size = job.config.chunk_size
    lo, hi = chunk * size, min((chunk + 1) * size, len(job.poses))
    arrays = _render(job, lo, hi)
    record: dict[str, Any] = {"chunk": chunk, "count": hi - lo, "arrays": {}}
    for name, info in job.arrays.items():
        array = arrays[name]
        if array.shape[1:] != info.stored_shape or str(array.dtype) != info.stored_dtype:  # never expected
            raise CacheError(f"chunk {chunk}: array {name} came out {array.shape} {array.dtype}, not as the probe")
        data = _npy_bytes(array)
        write_bytes_atomic(chunk_array_path(Path(job.out), name, chunk), data)
        record["arrays"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    write_json_atomic(chunk_record_path(Path(job.out), chunk), record)
    return chunk


_WORKER_JOB: _Job | None = None


def _init_worker(job: _Job) -> None:
    global _WORKER_JOB
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)  # parallelism comes from the worker processes
    for path in set(job.stores.values()):
        _sdmap(path)
    for source in {s for s in job.hd_sources if s is not None}:
        _hdmap(source)
    _WORKER_JOB = job


def _worker_build(chunk: int) -> int:
    assert _WORKER_JOB is not None
    return _build_one(_WORKER_JOB, chunk)


# ----------------------------------------------------------------------------------------------------


def _bar_disabled(progress: bool | None) -> bool | None:
    """tqdm's ``disable``: ``None`` (auto) hides the bar when stderr is not a terminal."""
    return None if progress is None else not progress


def _remove_stale_temporaries(out: Path, chunks: Iterable[int]) -> None:
    """Delete temporary files a killed build left for ``chunks`` (only this shard's, never another's)."""
    wanted = {f"{c:05d}" for c in chunks}
    for tmp in (out / "chunks").glob(".*"):
        stem = tmp.name[1:].split(".", 1)[0]  # ".sd-00012.npy.abc123.npy" -> "sd-00012"
        if stem.rsplit("-", 1)[-1] in wanted or stem in wanted:
            tmp.unlink(missing_ok=True)


def _fingerprint(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a manifest that must match for a cache to be reused (paths may differ)."""
    return {
        "config": manifest["config"],
        "store_sha256": {city: s["sha256"] for city, s in manifest["stores"].items()},
        "hd_sha256": sorted(manifest["hd_sources"].values()),
        "samples_sha256": manifest["samples_sha256"],
        "arrays": manifest["arrays"],
    }


def _differences(old: object, new: object, prefix: str = "") -> list[str]:
    """Dotted names of the entries that differ (``config.spec.resolution``), the leaves of nested dicts."""
    if isinstance(old, dict) and isinstance(new, dict):
        found: list[str] = []
        for key in list(new) + [k for k in old if k not in new]:
            found += _differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return found
    return [] if old == new else [prefix.rstrip(".")]


def build_cache(
    out: str | Path,
    samples: PoseSet | CacheSamples,
    stores: Mapping[str | None, str | Path],
    config: CacheConfig | None = None,
    hd_sources: Sequence[str | Path | None] | None = None,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    progress: bool | None = None,
) -> BuildSummary:
    """Rasterise every sample into the cache directory ``out``; resumable (rerun to finish it).

    ``samples``: a :class:`PoseSet`, or :class:`CacheSamples` (then its HD sources are used unless
    ``hd_sources`` is given). ``stores`` maps a city name to its SD-map store (a single store may serve
    samples of unknown city). ``config`` (default :class:`CacheConfig`\\ ()) says what is drawn.
    ``hd_sources``: per sample, the HD map (nuScenes map-expansion JSON or AV2 log directory) of its
    targets: ``gt``, and ``instances`` / ``directions`` when ``config`` asks for them; ``None``: SD
    priors only. ``workers`` processes render chunks in parallel. ``shard=(i, n)``: build only chunks
    ``c`` with ``c % n == i`` (a cluster job array builds one cache together).
    """
    config = CacheConfig() if config is None else config
    if isinstance(samples, CacheSamples):
        hd_sources = samples.hd_sources if hd_sources is None else hd_sources
        samples = samples.samples
    out = Path(out)
    workers = positive_int("workers", workers)
    i_shard, n_shard = _check_shard(shard)
    if out.exists() and not out.is_dir():
        raise CacheError(f"{out} is a file; the cache is a directory (give a new or empty --out)")
    if len(samples) == 0:
        raise CacheError("no samples to cache")
    store_paths = _resolve_stores(samples, stores)
    with_hd = hd_sources is not None
    hd_list: list[str | None] = [None] * len(samples)
    if hd_sources is not None:
        hd_list = [str(s) if s is not None else None for s in hd_sources]
    if len(hd_list) != len(samples):
        raise CacheError(f"{len(hd_list)} HD map sources for {len(samples)} samples")
    if with_hd and None in hd_list:
        missing = samples.sample_ids[hd_list.index(None)]
        raise CacheError(f"sample {missing!r} has no HD map source")
    if not with_hd and (config.instances or config.directions):
        raise ConfigError("instance and direction targets are drawn from an HD map; give an HD map source (hdmap)")
    hd_digests = {src: hd_source_digest(src) for src in sorted({s for s in hd_list if s is not None})}

    job = _Job(str(out), samples.poses, list(samples.sample_ids), list(samples.cities), hd_list, store_paths, config)
    probe = _render(job, 0, 1, encode=False)
    job.arrays = {name: ArrayInfo.of(a[0], ENCODING.get(name, "raw")) for name, a in probe.items()}
    n_chunks = -(-len(samples) // config.chunk_size)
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
        "samples_sha256": samples_digest(samples, hd_list),
        "chunk_size": config.chunk_size,
        "n_chunks": n_chunks,
        "arrays": {name: info.to_dict() for name, info in job.arrays.items()},
    }
    _check_or_write_manifest(out, manifest, samples, hd_list, config.chunk_size)

    mine = list(iter_chunk_ids(n_chunks, (i_shard, n_shard)))
    todo = [c for c in mine if not chunk_done(out, c, job.arrays)]
    _remove_stale_temporaries(out, todo)
    _run(job, todo, len(mine), workers, f"caching {out.name}", progress)
    return {
        "chunks": n_chunks,
        "built": len(todo),
        "skipped": len(mine) - len(todo),
        "shard": f"{i_shard}/{n_shard}",
        "samples": len(samples),
    }


def _check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    try:
        i_shard, n_shard = (int(v) for v in shard)
    except (TypeError, ValueError):
        raise ConfigError(f"shard must be (i, n) with 0 <= i < n; got {shard!r}") from None
    if not (n_shard >= 1 and 0 <= i_shard < n_shard):
        raise ConfigError(f"shard must be i/n with 0 <= i < n; got {i_shard}/{n_shard}")
    return i_shard, n_shard


def _run(job: _Job, todo: list[int], total: int, workers: int, desc: str, progress: bool | None) -> None:
    """Build the chunks ``todo`` in this process or in ``workers`` spawned processes, with a progress bar."""
    from tqdm import tqdm

    bar = tqdm(total=total, initial=total - len(todo), desc=desc, unit=" chunks", disable=_bar_disabled(progress))
    try:
        if workers <= 1 or len(todo) <= 1:
            for chunk in todo:
                _build_one(job, chunk)
                bar.update()
        else:
            # spawn, not fork: OpenCV's thread pool deadlocks in a forked child once the parent has used
            # it. Each worker loads its stores / HD maps once, in its initializer.
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(job,)) as pool:
                for _ in pool.imap_unordered(_worker_build, todo):
                    bar.update()
    finally:
        bar.close()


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


def _check_or_write_manifest(
    out: Path, manifest: dict[str, Any], samples: PoseSet, hd_sources: list[str | None], chunk_size: int
) -> None:
    import json

    path = out / "manifest.json"
    if path.exists():
        try:
            existing = json.loads(path.read_text())
            version = existing["format_version"]
        except (OSError, ValueError, KeyError, TypeError):
            raise CacheError(f"{out} holds an unreadable manifest; remove the directory or use another --out") from None
        check_format_version(out, version)
        try:
            old = _fingerprint(existing)
        except (KeyError, TypeError, AttributeError):
            raise CacheError(f"{out} holds an unreadable manifest; remove the directory or use another --out") from None
        differ = _differences(old, _fingerprint(manifest))
        if differ:
            raise CacheError(
                f"{out} was built with another configuration ({', '.join(differ)} differ); use another --out or delete it"
            )
        if (out / "index.parquet").is_file():
            return
    elif out.exists() and not all(_cache_entry(p) for p in out.iterdir()):
        raise CacheError(f"{out} exists and is not an sdprior cache; choose an empty or new directory")
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    _write_index(out, samples, hd_sources, chunk_size)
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
    with atomic_path(out / "index.parquet", suffix=".parquet") as tmp:
        pq.write_table(index, tmp)


def _cache_entry(path: Path) -> bool:
    """True for what a cache directory may hold before its manifest exists (another shard starting)."""
    return path.name in ("chunks", "index.parquet") or path.name.startswith(".")


def verify_cache(path: str | Path, progress: bool | None = None) -> VerifyReport:
    """Check every chunk: completion record, array files, sha256, stored shape and dtype.

    Returns ``{"chunks": n, "ok": k, "missing": [...], "corrupt": [{"chunk", "array", "problem"}...]}``.
    """
    from tqdm import tqdm

    from ..store import file_sha256

    out = Path(path)
    manifest = read_manifest(out)
    infos = array_infos(manifest)
    missing: list[int] = []
    corrupt: list[ChunkProblem] = []
    n_chunks, chunk_size, total = manifest["n_chunks"], manifest["chunk_size"], manifest["samples"]
    for chunk in tqdm(range(n_chunks), desc=f"verifying {out.name}", unit=" chunks", disable=_bar_disabled(progress)):
        if not chunk_record_path(out, chunk).is_file():
            missing.append(chunk)
            continue
        record = read_record(out, chunk)
        if record is None:
            corrupt.append({"chunk": chunk, "array": None, "problem": "malformed completion record"})
            continue
        expected_count = min(chunk_size, total - chunk * chunk_size)
        for name, info in infos.items():
            entry = record["arrays"].get(name)
            array_path = chunk_array_path(out, name, chunk)
            problem = None
            if entry is None or not array_path.is_file():
                problem = "array file missing"
            elif file_sha256(array_path) != entry["sha256"]:
                problem = "sha256 mismatch"
            else:
                array = np.load(array_path, mmap_mode="r")
                want = (expected_count, *info.stored_shape)
                if array.shape != want or str(array.dtype) != info.stored_dtype:
                    problem = f"shape/dtype {array.shape} {array.dtype} != {want} {info.stored_dtype}"
            if problem:
                corrupt.append({"chunk": chunk, "array": name, "problem": problem})
    bad = len({c["chunk"] for c in corrupt})
    return {"chunks": n_chunks, "ok": n_chunks - len(missing) - bad, "missing": missing, "corrupt": corrupt}


def iter_chunk_ids(n_chunks: int, shard: tuple[int, int]) -> Iterable[int]:
    """Chunks of shard ``(i, n)``: those with ``chunk % n == i``."""
    return range(shard[0], n_chunks, shard[1])
