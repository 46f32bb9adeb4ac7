"""What the per-sample side tables of a training cache share (``cameras.parquet``, ``lidar.parquet``,
``sd_vectors.parquet``): a parquet file of rows sorted by a ``sample`` column (the cache's sample index),
JSON schema metadata under one key with ``format_version``, ``samples`` and ``samples_sha256`` (the
manifest's, tying the file to its cache), written atomically with zstd; read back with one-line
:class:`~sdprior.errors.CacheError` for a damaged file, another format, other samples or unsorted rows.

Each table's module keeps only what differs (its columns, its metadata, its index). The sensor tables
(cameras, LiDAR) also share how their records are gathered from a dataset root: :func:`av2_sample`,
:func:`no_sensor_data`, :func:`missing_files`, :func:`missing_files_error`. pyarrow is imported inside
the functions.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CacheError, ConfigError, DatasetError


@dataclass(frozen=True)
class SideTable:
    """One kind of side table: its file ``name``, metadata ``meta_key``, ``version``, and the words of
    its messages (``kind``: "camera" in "of camera format 2"; ``holds``: "cameras" in "has cameras of
    N samples"; ``rebuild``: the advice ending an error)."""

    name: str
    meta_key: bytes
    version: int
    kind: str
    holds: str
    rebuild: str

    def write(self, out: str | Path, table: Any, meta: Mapping[str, Any]) -> Path:
        """Write the pyarrow ``table`` with ``meta`` (``format_version`` first, as every table has it) as
        ``<out>/<name>`` atomically (replacing an older one) and return its path."""
        import pyarrow.parquet as pq

        from ..atomicio import atomic_path

        full = {"format_version": self.version, **meta}
        table = table.replace_schema_metadata({self.meta_key: json.dumps(full).encode()})
        path = Path(out) / self.name
        with atomic_path(path, suffix=".parquet") as tmp:
            pq.write_table(table, tmp, compression="zstd")
        return path

    def load(self, path: Path) -> tuple[Any, dict[str, Any]]:
        """The table at ``path`` and its metadata (raising what pyarrow and json raise: use within
        :meth:`reading`)."""
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        meta: dict[str, Any] = json.loads((table.schema.metadata or {})[self.meta_key])
        return table, meta

    @contextmanager
    def reading(self, path: Path) -> Iterator[None]:
        """Turn any error of reading ``path`` and its columns into a one-line :class:`CacheError`."""
        try:
            yield
        except Exception as exc:  # pyarrow and json raise many kinds on a damaged file
            raise CacheError(f"{path} is unreadable ({type(exc).__name__}); {self.rebuild}") from None

    def check_version(self, path: Path, meta: Mapping[str, Any]) -> None:
        """:class:`CacheError` unless the file is of this sdprior's format version."""
        if meta.get("format_version") != self.version:
            raise CacheError(f"{path} is of {self.kind} format {meta.get('format_version')}, not {self.version}")

    def sample_starts(
        self,
        path: Path,
        meta: Mapping[str, Any],
        sample: np.ndarray,
        n_samples: int | None = None,
        samples_sha256: str | None = None,
        row: str | None = None,
    ) -> np.ndarray:
        """Row ``starts`` (n + 1 entries: sample i is rows ``starts[i]:starts[i + 1]``) of the ``sample``
        column, checked to be of the cache's samples (``samples_sha256``, ``n_samples`` where given) and
        sorted; with ``row`` (e.g. "image"), every sample must have at least one."""
        n = int(meta["samples"])
        if samples_sha256 is not None and meta.get("samples_sha256") != samples_sha256:
            raise CacheError(f"{path} is of other samples than its cache; {self.rebuild}")
        if n_samples is not None and n != n_samples:
            raise CacheError(f"{path} has {self.holds} of {n} samples, the cache {n_samples}; {self.rebuild}")
        if len(sample) and (np.any(np.diff(sample) < 0) or sample[-1] >= n or sample[0] < 0):
            raise CacheError(f"{path}: its sample column is not sorted sample indices")
        starts = np.searchsorted(sample, np.arange(n + 1))
        if row is not None and np.any(np.diff(starts) == 0):
            raise CacheError(f"{path}: sample {int(np.flatnonzero(np.diff(starts) == 0)[0])} has no {row}")
        return starts

    def problem(self, root: Path, open_index: Callable[[Path], Any], files: str | None = None) -> str | None:
        """Why ``<root>/<name>`` cannot be opened by ``open_index`` (its :class:`CacheError`) or, with
        ``files`` (e.g. "images"), names files that are gone from the index's ``root`` (its
        ``all_files()``); ``None`` if neither (also ``None`` for a cache without this table)."""
        path = root / self.name
        if not path.exists():
            return None
        try:
            index = open_index(path)
        except CacheError as exc:
            return str(exc)
        if files is None:
            return None
        recorded = index.all_files()
        missing = [f for f in recorded if not (index.root / f).is_file()]
        if missing:
            return (
                f"{self.name}: {len(missing)} of its {len(recorded)} {files} are missing under {index.root} "
                f"(first {missing[0]}): restore them, or {self.rebuild} where the dataset is now"
            )
        return None


def fixed_matrices(values: Iterable[np.ndarray], n: int) -> Any:
    """A pyarrow fixed-size list array of n float64 per row from arrays of n values each (any shape)."""
    import pyarrow as pa

    arrays = [np.asarray(v).reshape(-1) for v in values]
    flat = np.concatenate(arrays) if arrays else np.zeros(0)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), n)


def square_matrices(column: Any, n: int) -> np.ndarray:
    """A column of fixed-size lists of n * n values read back as an (rows, n, n) array."""
    import pyarrow as pa

    flat = pa.concat_arrays(column.chunks) if column.num_chunks != 1 else column.chunk(0)
    return flat.flatten().to_numpy().reshape(-1, n, n)


def av2_sample(sample_id: str, logs: Mapping[str, Path], root: Path) -> tuple[str, int]:
    """An Argoverse 2 sample id ``<log_id>_<timestamp_ns>`` split into its log id (one of ``logs``) and
    timestamp; :class:`DatasetError` otherwise."""
    log_id, _, stamp = sample_id.rpartition("_")
    if log_id not in logs or not stamp.isdigit():
        raise DatasetError(f"sample {sample_id!r} is not <log_id>_<timestamp_ns> of a log under {root}")
    return log_id, int(stamp)


def no_sensor_data(needs: str, source: str | None) -> ConfigError:
    """The error for samples of a ``source`` without sensor data; ``needs`` says what would do (e.g.
    "lidar needs samples of a dataset with sweep files")."""
    return ConfigError(
        f"{needs} (--dataroot or --av2-root), not "
        f"{source or 'bare poses'}: pose files and lane poses have no sensor data"
    )


def missing_files(base: Path, files: Iterable[str]) -> list[Path]:
    """The distinct ``files`` (relative to ``base``), sorted, that are not files under ``base``."""
    return [base / f for f in sorted(set(files)) if not (base / f).is_file()]


def missing_files_error(what: str, plural: str, missing: list[Path]) -> DatasetError:
    """'<what> not found: <first> (N of the samples' <plural> are missing)' for the ``missing`` files."""
    return DatasetError(
        f"{what} not found: {missing[0]}"
        + (f" ({len(missing)} of the samples' {plural} are missing)" if len(missing) > 1 else "")
    )
