"""Build and verify training caches (see :mod:`sdprior.cache` for the layout)."""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from .. import __version__
from ..atomicio import atomic_path, write_bytes_atomic, write_json_atomic
from ..errors import CacheError, InputFileError
from ..poses.poseset import PoseSet
from ..settings import DEFAULT_RANGE_M, DEFAULT_RESOLUTION_M, DEFAULT_THICKNESS_PX
from ..store import file_sha256

FORMAT = "sdprior-cache"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class CacheConfig:
    """Raster configuration of a cache (passed to :func:`sdprior.rasterize`), plus the chunk size."""

    range_m: tuple[float, float] = DEFAULT_RANGE_M
    resolution: float = DEFAULT_RESOLUTION_M
    thickness_px: int = DEFAULT_THICKNESS_PX
    thickness_m: float | None = None
    channels: str = "skeleton"
    noise_xy_m: float = 0.0
    noise_yaw_deg: float = 0.0
    seed: int = 0
    chunk_size: int = 256

    def raster_kwargs(self) -> dict[str, Any]:
        return {
            "range_m": tuple(self.range_m),
            "resolution": self.resolution,
            "thickness_px": self.thickness_px,
            "thickness_m": self.thickness_m,
            "channels": self.channels,
            "noise_xy_m": self.noise_xy_m,
            "noise_yaw_deg": self.noise_yaw_deg,
            "seed": self.seed,
        }

    def gt_kwargs(self) -> dict[str, Any]:
        return {
            "range_m": tuple(self.range_m),
            "resolution": self.resolution,
            "thickness_px": self.thickness_px,
            "thickness_m": self.thickness_m,
        }


def hd_source_digest(source: str | Path) -> str:
    """sha256 identifying an HD map source: the JSON file, or an AV2 log's map archive."""
    from ..hdmap.av2 import find_archive

    path = Path(source)
    if path.is_dir():
        path = find_archive(path)
    if not path.is_file():
        raise InputFileError(f"HD map not found: {source}")
    return file_sha256(path)


# ----------------------------------------------------------------------------------------------------
# workers: each process loads every store / HD map it needs once


_LOADED: dict[tuple[str, str], Any] = {}


def _load(kind: str, path: str) -> Any:
    key = (kind, path)
    if key not in _LOADED:
        if kind == "sd":
            from ..store import load_sdmap

            _LOADED[key] = load_sdmap(path)
        else:
            from ..hdmap import load_hdmap

            _LOADED[key] = load_hdmap(path)
    return _LOADED[key]


@dataclass
class _Job:
    """What a worker needs to build any chunk (picklable)."""

    out: str
    poses: np.ndarray
    cities: list[str | None]
    hd_sources: list[str | None]
    stores: dict[str, str]
    config: CacheConfig
    with_gt: bool


def _render_chunk(job: _Job, chunk: int) -> dict[str, np.ndarray]:
    from ..raster.sd import rasterize

    cfg = job.config
    lo, hi = chunk * cfg.chunk_size, min((chunk + 1) * cfg.chunk_size, len(job.poses))
    index = np.arange(lo, hi)
    groups: dict[tuple[str, str | None], list[int]] = {}
    for i in index:
        groups.setdefault((_store_key(job.stores, job.cities[i]), job.hd_sources[i]), []).append(int(i))
    arrays: dict[str, np.ndarray] = {}
    for (store_key, hd_source), rows in groups.items():
        rows_arr = np.asarray(rows)
        sd = rasterize(
            _load("sd", job.stores[store_key]), job.poses[rows_arr], sample_indices=rows_arr, **cfg.raster_kwargs()
        )
        parts = {"sd": sd}
        if job.with_gt:
            from ..raster.hd import rasterize_hdmap

            parts["gt"] = rasterize_hdmap(_load("hd", hd_source), job.poses[rows_arr], **cfg.gt_kwargs())
        for name, part in parts.items():
            if name not in arrays:
                arrays[name] = np.zeros((hi - lo, *part.shape[1:]), dtype=part.dtype)
            arrays[name][rows_arr - lo] = part
    return arrays


def _store_key(stores: Mapping[str, str], city: str | None) -> str:
    if city in stores:
        return city  # type: ignore[return-value]
    return next(iter(stores))  # single store serving samples of unknown city (checked in build_cache)


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def _build_one(job: _Job, chunk: int) -> int:
    """Render chunk ``chunk``, write its arrays atomically, then its completion record."""
    arrays = _render_chunk(job, chunk)
    record: dict[str, Any] = {"chunk": chunk, "count": int(next(iter(arrays.values())).shape[0]), "arrays": {}}
    chunks = Path(job.out) / "chunks"
    for name, array in arrays.items():
        data = _npy_bytes(array)
        write_bytes_atomic(chunks / f"{name}-{chunk:05d}.npy", data)
        record["arrays"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    write_json_atomic(chunks / f"{chunk:05d}.json", record)
    return chunk


_WORKER_JOB: _Job | None = None


def _init_worker(job: _Job) -> None:
    global _WORKER_JOB
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)  # parallelism comes from the worker processes
    for path in set(job.stores.values()):
        _load("sd", path)
    for source in set(job.hd_sources) - {None}:
        _load("hd", source)
    _WORKER_JOB = job


def _worker_build(chunk: int) -> int:
    assert _WORKER_JOB is not None
    return _build_one(_WORKER_JOB, chunk)


# ----------------------------------------------------------------------------------------------------


def _bar_disabled(progress: bool | None) -> bool | None:
    """tqdm's ``disable``: ``None`` (auto) hides the bar when stderr is not a terminal."""
    return None if progress is None else not progress


def _read_record(out: Path, chunk: int) -> dict[str, Any] | None:
    """A chunk's completion record, or ``None`` when it is missing or malformed."""
    try:
        record = json.loads((out / "chunks" / f"{chunk:05d}.json").read_text())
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


def _chunk_done(out: Path, chunk: int) -> bool:
    """Cheap completeness check (record present and well-formed, array files of the recorded size)."""
    record = _read_record(out, chunk)
    if record is None:
        return False
    for name, info in record["arrays"].items():
        array_path = out / "chunks" / f"{name}-{chunk:05d}.npy"
        if not array_path.is_file() or array_path.stat().st_size != info["bytes"]:
            return False
    return True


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
        "format_version": manifest["format_version"],
        "config": manifest["config"],
        "store_sha256": {city: s["sha256"] for city, s in manifest["stores"].items()},
        "hd_sha256": sorted(manifest["hd_sources"].values()),
        "samples_sha256": manifest["samples_sha256"],
        "arrays": manifest["arrays"],
    }


def samples_digest(samples: PoseSet, hd_sources: Sequence[str | None]) -> str:
    """sha256 over poses, sample ids, cities and HD sources: identifies the sample list of a cache."""
    digest = hashlib.sha256(np.ascontiguousarray(samples.poses).tobytes())
    digest.update(json.dumps([samples.sample_ids, samples.cities, list(hd_sources)]).encode("utf-8"))
    return digest.hexdigest()


def build_cache(
    out: str | Path,
    samples: PoseSet,
    stores: Mapping[str | None, str | Path],
    config: CacheConfig = CacheConfig(),
    hd_sources: Sequence[str | None] | None = None,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    progress: bool | None = None,
) -> dict[str, Any]:
    """Rasterise every sample of ``samples`` into the cache directory ``out``; resumable.

    ``stores`` maps a city name to its SD-map store (a single store may serve samples of unknown city).
    ``hd_sources``: per sample, the HD map (nuScenes map-expansion JSON or AV2 log directory) to
    rasterise ground truth from, stored as array ``gt``; ``None``: SD priors only.
    ``shard=(i, n)``: build only chunks ``c`` with ``c % n == i`` (a cluster job array builds one cache
    together). Returns a summary (chunks built, skipped, total).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CacheError(f"{out} is a file; the cache is a directory (give a new or empty --out)")
    if len(samples) == 0:
        raise CacheError("no samples to cache")
    i_shard, n_shard = shard
    if not (n_shard >= 1 and 0 <= i_shard < n_shard):
        raise CacheError(f"--shard must be i/n with 0 <= i < n (got {i_shard}/{n_shard})")
    if config.chunk_size < 1:
        raise CacheError("chunk size must be at least 1")
    store_paths = _resolve_stores(samples, stores)
    with_gt = hd_sources is not None
    hd_list = [str(s) if s is not None else None for s in hd_sources] if with_gt else [None] * len(samples)
    if len(hd_list) != len(samples):
        raise CacheError(f"{len(hd_list)} HD map sources for {len(samples)} samples")
    if with_gt and None in hd_list:
        missing = samples.sample_ids[hd_list.index(None)]
        raise CacheError(f"sample {missing!r} has no HD map source")
    hd_digests = {src: hd_source_digest(src) for src in sorted(set(hd_list) - {None})}

    job = _Job(str(out), samples.poses, list(samples.cities), hd_list, store_paths, config, with_gt)
    probe = _render_chunk(_Job(**{**job.__dict__, "config": CacheConfig(**{**asdict(config), "chunk_size": 1})}), 0)
    n_chunks = -(-len(samples) // config.chunk_size)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "tool": f"sdprior {__version__}",
        "config": {**asdict(config), "range_m": list(config.range_m)},
        "stores": {
            city: {"path": str(Path(p).resolve()), "sha256": _load("sd", p).sha256} for city, p in store_paths.items()
        },
        "hd_sources": hd_digests,
        "samples": len(samples),
        "samples_sha256": samples_digest(samples, hd_list),
        "chunk_size": config.chunk_size,
        "n_chunks": n_chunks,
        "arrays": {name: {"dtype": str(a.dtype), "shape": list(a.shape[1:])} for name, a in probe.items()},
    }
    _check_or_write_manifest(out, manifest, samples, hd_list, config.chunk_size)

    mine = list(iter_chunk_ids(n_chunks, shard))
    todo = [c for c in mine if not _chunk_done(out, c)]
    _remove_stale_temporaries(out, todo)
    bar = tqdm(
        total=len(mine),
        initial=len(mine) - len(todo),
        desc=f"caching {out.name}",
        unit=" chunks",
        disable=_bar_disabled(progress),
    )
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
    return {
        "chunks": n_chunks,
        "built": len(todo),
        "skipped": len(mine) - len(todo),
        "shard": f"{i_shard}/{n_shard}",
        "samples": len(samples),
    }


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
    path = out / "manifest.json"
    if path.exists():
        try:
            existing = json.loads(path.read_text())
            old, new = _fingerprint(existing), _fingerprint(manifest)
        except (OSError, ValueError, KeyError):
            raise CacheError(f"{out} holds an unreadable manifest; remove the directory or use another --out") from None
        if old != new:
            differ = ", ".join(k for k in new if old.get(k) != new[k])
            raise CacheError(
                f"{out} was built with another configuration ({differ} differ); use another --out or delete it"
            )
        if (out / "index.parquet").is_file():
            return
    elif out.exists() and not all(_cache_entry(p) for p in out.iterdir()):
        raise CacheError(f"{out} exists and is not an sdprior cache; choose an empty or new directory")
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    n = len(samples)
    index = pa.table(
        {
            "index": pa.array(np.arange(n, dtype=np.int64)),
            "sample_id": pa.array(samples.sample_ids, pa.string()),
            "city": pa.array(samples.cities, pa.string()),
            "x": pa.array(samples.poses[:, 0]),
            "y": pa.array(samples.poses[:, 1]),
            "yaw_deg": pa.array(samples.poses[:, 2]),
            "hd_source": pa.array(hd_sources, pa.string()),
            "chunk": pa.array(np.arange(n, dtype=np.int64) // chunk_size),
            "offset": pa.array(np.arange(n, dtype=np.int64) % chunk_size),
        }
    )
    with atomic_path(out / "index.parquet", suffix=".parquet") as tmp:
        pq.write_table(index, tmp)
    write_json_atomic(path, manifest)


def _cache_entry(path: Path) -> bool:
    """True for what a cache directory may hold before its manifest exists (another shard starting)."""
    return path.name in ("chunks", "index.parquet") or path.name.startswith(".")


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a cache directory (:class:`CacheError` if it is not a cache)."""
    manifest_path = Path(path) / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path} is not an sdprior cache (no manifest.json)") from None
    except (OSError, ValueError) as exc:
        raise CacheError(f"{manifest_path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CacheError(f"{path} is not an sdprior cache")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise CacheError(
            f"{path}: cache format version {manifest.get('format_version')} is not supported (expected {FORMAT_VERSION})"
        )
    missing = [k for k in ("n_chunks", "chunk_size", "samples", "arrays", "config") if k not in manifest]
    if missing:
        raise CacheError(f"{manifest_path}: manifest lacks {', '.join(missing)}; the cache is damaged")
    return manifest


def verify_cache(path: str | Path, progress: bool | None = None) -> dict[str, Any]:
    """Check every chunk: completion record, array files, sha256, shape and dtype.

    Returns ``{"chunks": n, "ok": k, "missing": [...], "corrupt": [{"chunk", "array", "problem"}...]}``.
    """
    out = Path(path)
    manifest = read_manifest(out)
    missing: list[int] = []
    corrupt: list[dict[str, Any]] = []
    n_chunks, chunk_size, total = manifest["n_chunks"], manifest["chunk_size"], manifest["samples"]
    for chunk in tqdm(range(n_chunks), desc=f"verifying {out.name}", unit=" chunks", disable=_bar_disabled(progress)):
        if not (out / "chunks" / f"{chunk:05d}.json").is_file():
            missing.append(chunk)
            continue
        record = _read_record(out, chunk)
        if record is None:
            corrupt.append({"chunk": chunk, "array": None, "problem": "malformed completion record"})
            continue
        expected_count = min(chunk_size, total - chunk * chunk_size)
        for name, spec in manifest["arrays"].items():
            info = record.get("arrays", {}).get(name)
            array_path = out / "chunks" / f"{name}-{chunk:05d}.npy"
            problem = None
            if info is None or not array_path.is_file():
                problem = "array file missing"
            elif file_sha256(array_path) != info["sha256"]:
                problem = "sha256 mismatch"
            else:
                array = np.load(array_path, mmap_mode="r")
                if array.shape != (expected_count, *spec["shape"]) or str(array.dtype) != spec["dtype"]:
                    problem = (
                        f"shape/dtype {array.shape} {array.dtype} != {(expected_count, *spec['shape'])} {spec['dtype']}"
                    )
            if problem:
                corrupt.append({"chunk": chunk, "array": name, "problem": problem})
    bad = len({c["chunk"] for c in corrupt})
    return {"chunks": n_chunks, "ok": n_chunks - len(missing) - bad, "missing": missing, "corrupt": corrupt}


def iter_chunk_ids(n_chunks: int, shard: tuple[int, int]) -> Iterable[int]:
    """Chunks of shard ``(i, n)``: those with ``chunk % n == i``."""
    return range(shard[0], n_chunks, shard[1])
