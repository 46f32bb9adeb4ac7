"""Verify a cache: every chunk against the manifest's configuration, and the index against the manifest.

:func:`check_chunk` is the one check of a chunk: the builder runs it on every existing chunk when a
build is rerun (so a rerun rebuilds exactly the chunks that fail it) and :func:`verify_cache` on each.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from .layout import (
    INDEX_NAME,
    ArrayInfo,
    array_infos,
    chunk_array_path,
    chunk_count,
    chunk_record_path,
    configuration_digest,
    read_manifest,
    read_record,
    samples_digest,
)

#: the index columns, in order
INDEX_COLUMNS = ("index", "sample_id", "city", "x", "y", "yaw_deg", "hd_source", "chunk", "offset")


class ChunkProblem(TypedDict):
    chunk: int
    array: str | None
    problem: str


class VerifyReport(TypedDict):
    """What :func:`verify_cache` found: ``problems`` are those of the cache as a whole (its index)."""

    chunks: int
    ok: int
    missing: list[int]
    corrupt: list[ChunkProblem]
    problems: list[str]


def check_chunk(
    root: Path, chunk: int, infos: Mapping[str, ArrayInfo], count: int, config_sha256: str
) -> tuple[bool, list[ChunkProblem]]:
    """``(missing, problems)`` of chunk ``chunk``: missing when it has no completion record; problems
    when the record is malformed, is of another configuration or sample count, lists other arrays, or
    an array file is missing, of another size, sha256, stored dtype or shape than the record and the
    manifest (``infos``) say. A chunk is good when neither."""
    from ..store import file_sha256

    if not chunk_record_path(root, chunk).is_file():
        return True, []

    def bad(array: str | None, problem: str) -> tuple[bool, list[ChunkProblem]]:
        return False, [{"chunk": chunk, "array": array, "problem": problem}]

    record = read_record(root, chunk)
    if record is None:
        return bad(None, "malformed completion record")
    if record["config_sha256"] != config_sha256:
        return bad(None, "built with another configuration (its record's configuration digest differs)")
    if record["count"] != count:
        return bad(None, f"record says {record['count']} samples, the manifest {count}")
    listed: dict[str, Any] = record["arrays"]
    if set(listed) != set(infos):
        return bad(None, f"record lists arrays {', '.join(sorted(listed))}, the manifest {', '.join(sorted(infos))}")
    problems: list[ChunkProblem] = []
    for name, info in infos.items():
        entry = listed[name]
        path = chunk_array_path(root, name, chunk)
        want_shape = [count, *info.stored_shape]
        problem = None
        if entry["dtype"] != info.stored_dtype or entry["shape"] != want_shape or entry["encoding"] != info.encoding:
            problem = (
                f"record says {entry['encoding']} {entry['dtype']} {entry['shape']}, the manifest "
                f"{info.encoding} {info.stored_dtype} {want_shape}"
            )
        elif not path.is_file():
            problem = "array file missing"
        elif path.stat().st_size != entry["bytes"]:
            problem = f"size {path.stat().st_size:,} bytes, record says {entry['bytes']:,} (truncated or overwritten)"
        elif file_sha256(path) != entry["sha256"]:
            problem = "sha256 mismatch"
        else:
            try:
                array = np.load(path, mmap_mode="r", allow_pickle=False)
                shape, dtype = list(array.shape), str(array.dtype)
            except (OSError, ValueError) as exc:
                shape, dtype = [], f"unreadable ({type(exc).__name__})"
            if shape != want_shape or dtype != info.stored_dtype:
                problem = f"holds {dtype} {shape}, the manifest says {info.stored_dtype} {want_shape}"
        if problem:
            problems.append({"chunk": chunk, "array": name, "problem": problem})
    return False, problems


def index_problem(root: Path, manifest: Mapping[str, Any]) -> str | None:
    """Why ``index.parquet`` is missing, unreadable or disagrees with the manifest, or ``None``."""
    path = root / INDEX_NAME
    if not path.is_file():
        return f"{INDEX_NAME} missing"
    try:
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        columns = {name: table.column(name) for name in INDEX_COLUMNS}
    except Exception as exc:  # pyarrow raises many kinds on a damaged file
        return f"{INDEX_NAME} unreadable ({type(exc).__name__})"
    n, size = int(manifest["samples"]), int(manifest["chunk_size"])
    if table.num_rows != n:
        return f"{INDEX_NAME} has {table.num_rows} rows, the manifest {n} samples"
    rows = np.arange(n, dtype=np.int64)
    layout = (columns["index"], rows), (columns["chunk"], rows // size), (columns["offset"], rows % size)
    if not all(np.array_equal(col.to_numpy(), want) for col, want in layout):
        return f"{INDEX_NAME}: index, chunk or offset columns disagree with the manifest"
    poses = np.column_stack([columns[c].to_numpy() for c in ("x", "y", "yaw_deg")]).astype(np.float64)
    hd_sources: list[str | None] = columns["hd_source"].to_pylist()
    hd_digests = [manifest["hd_sources"].get(s) if s is not None else None for s in hd_sources]
    digest = samples_digest(poses, columns["sample_id"].to_pylist(), columns["city"].to_pylist(), hd_digests)
    if digest != manifest["samples_sha256"]:
        return f"{INDEX_NAME}: its samples are not those of the manifest (sample digest differs)"
    return None


def verify_cache(path: str | Path, progress: bool | None = None) -> VerifyReport:
    """Check the index, every chunk (see :func:`check_chunk`) and, for a cache built with ``--lidar``,
    that ``lidar.parquet`` reads and every sweep file it names exists (``--cameras``: ``cameras.parquet``
    and every image it names; ``--sd-vectors``: that ``sd_vectors.parquet`` reads and is of the cache's
    samples); :class:`~sdprior.errors.CacheError` when ``path`` is not a cache or its
    manifest is missing, unreadable or damaged.

    Returns ``{"chunks": n, "ok": k, "missing": [...], "corrupt": [{"chunk", "array", "problem"}...],
    "problems": [...]}`` (``problems``: of the index, the LiDAR recipes and the camera records).
    """
    from tqdm import tqdm

    out = Path(path)
    manifest = read_manifest(out)
    infos = array_infos(manifest)
    digest = configuration_digest(manifest)
    missing: list[int] = []
    corrupt: list[ChunkProblem] = []
    n_chunks = manifest["n_chunks"]
    disable = None if progress is None else not progress
    for chunk in tqdm(range(n_chunks), desc=f"verifying {out.name}", unit=" chunks", disable=disable):
        absent, problems = check_chunk(out, chunk, infos, chunk_count(manifest, chunk), digest)
        if absent:
            missing.append(chunk)
        corrupt += problems
    problem = index_problem(out, manifest)
    from .lidar import lidar_problem

    lidar = lidar_problem(out, int(manifest["samples"]), manifest["samples_sha256"])  # None without --lidar
    from .cameras import cameras_problem

    cameras = cameras_problem(out, int(manifest["samples"]), manifest["samples_sha256"])  # None without --cameras
    from .sd_vectors import sd_vectors_problem

    sd_vectors = sd_vectors_problem(out, int(manifest["samples"]), manifest["samples_sha256"])  # None without
    bad = len({c["chunk"] for c in corrupt})
    return {
        "chunks": n_chunks,
        "ok": n_chunks - len(missing) - bad,
        "missing": missing,
        "corrupt": corrupt,
        "problems": [p for p in (problem, lidar, cameras, sd_vectors) if p],
    }
