"""LiDAR in a training cache: ``lidar.parquet``, one row per sweep of every sample (a :class:`LidarRecipe`
each), so training reads the raw sweep files of the dataset root the cache records.

Why recipes and not points: a nuScenes sample of 3 sweeps is ~100k points (x, y, z, intensity, dt as
float32: ~2 MB), so storing the points of v1.0-trainval's 34,149 samples would take ~70 GB; its recipes
take a few hundred bytes per sample (see the README for the measured figure), and reading a sweep back
is milliseconds (:func:`~sdprior.sensors.read_recipe`).

Columns: ``sample`` (int64, the cache's sample index), ``sweep`` (int16, 0 = the sample's own sweep),
``file`` (string, relative to the root), ``transform`` (16 float64, row-major 4x4 file frame -> the
sample's ego frame), ``dt`` (float64 s), ``filter`` (16 float64: :attr:`LidarRecipe.filter_from_file`).
The schema metadata ``sdprior_lidar`` (JSON) holds ``root`` (absolute dataset root), ``format``
(``nuscenes`` / ``av2``), ``sweeps``, ``min_distance``, ``samples`` and ``samples_sha256`` (the
manifest's, tying the file to its cache). pyarrow is imported inside the functions.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CacheError, ConfigError, DatasetError
from ..sensors.recipe import LidarRecipe
from .layout import LIDAR_NAME
from .samples import CacheSamples

LIDAR_FORMAT_VERSION = 1
_META_KEY = b"sdprior_lidar"


@dataclass
class CacheLidar:
    """Every sample's recipe and where the sweep files are (``root``)."""

    root: Path
    format: str
    sweeps: int
    min_distance: float
    recipes: list[LidarRecipe]


def lidar_recipes(
    selected: CacheSamples, sweeps: int | None = None, min_distance: float = 2.2, progress: bool | None = None
) -> CacheLidar:
    """The recipe of every selected sample (nuScenes ``--dataroot`` or Argoverse 2 ``--av2-root``
    samples), every sweep file checked to exist. ``sweeps=None``: 3 for nuScenes, 1 for Argoverse 2.

    :class:`ConfigError` for samples of another source (pose files, lane poses: no sensor data),
    :class:`DatasetError` for a missing sweep file or a sample without a sweep.
    """
    from tqdm import tqdm

    from ..sensors.lidar import (
        DEFAULT_AV2_SWEEPS,
        DEFAULT_NUSCENES_SWEEPS,
        av2_city_from_ego,
        av2_recipe,
        check_sweep_options,
        nuscenes_recipe,
    )
    from ..sensors.nuscenes_tables import NuScenesSensorTables

    selection = selected.selection or {}
    source = selection.get("source")
    ids = selected.samples.sample_ids
    bar = {"desc": "LiDAR recipes", "unit": " samples", "disable": None if progress is None else not progress}
    recipes: list[LidarRecipe] = []
    if source == "nuscenes":
        sweeps = DEFAULT_NUSCENES_SWEEPS if sweeps is None else sweeps
        check_sweep_options(sweeps, min_distance)
        tables = NuScenesSensorTables(selection["dataroot"], selection.get("version"))
        root = tables.dataroot.resolve()
        recipes = [nuscenes_recipe(tables, token, sweeps, min_distance) for token in tqdm(ids, **bar)]
        file_format = "nuscenes"
    elif source == "av2":
        from ..poses.av2 import find_av2_log_dirs

        sweeps = DEFAULT_AV2_SWEEPS if sweeps is None else sweeps
        check_sweep_options(sweeps, min_distance)
        root = Path(selection["root"]).resolve()
        logs = {d.name: d for d in find_av2_log_dirs(root)}
        poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for sample_id in tqdm(ids, **bar):
            log_id, _, stamp = sample_id.rpartition("_")
            if log_id not in logs or not stamp.isdigit():
                raise DatasetError(f"sample {sample_id!r} is not <log_id>_<timestamp_ns> of a log under {root}")
            if log_id not in poses:
                poses[log_id] = av2_city_from_ego(logs[log_id])
            recipes.append(av2_recipe(logs[log_id], int(stamp), sweeps, min_distance, root=root, poses=poses[log_id]))
        file_format = "av2"
    else:
        raise ConfigError(
            "lidar needs samples of a dataset with sweep files (--dataroot or --av2-root), not "
            f"{source or 'bare poses'}: pose files and lane poses have no sensor data"
        )
    lidar = CacheLidar(root, file_format, int(sweeps), float(min_distance), recipes)
    missing = missing_sweep_files(lidar)
    if missing:
        raise DatasetError(
            f"LiDAR sweep file not found: {missing[0]}"
            + (f" ({len(missing)} of the samples' sweep files are missing)" if len(missing) > 1 else "")
        )
    return lidar


def missing_sweep_files(lidar: CacheLidar, root: Path | None = None) -> list[Path]:
    """Sweep files of the recipes that are not under ``root`` (default: the recorded root)."""
    base = lidar.root if root is None else root
    return [base / f for f in sorted({f for r in lidar.recipes for f in r.files}) if not (base / f).is_file()]


def write_lidar(out: str | Path, lidar: CacheLidar, samples_sha256: str) -> Path:
    """Write ``<out>/lidar.parquet`` atomically (replacing an older one) and return its path."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..atomicio import atomic_path

    recipes = lidar.recipes
    counts = np.array([r.sweeps for r in recipes], dtype=np.int64)
    flat16 = pa.list_(pa.float64(), 16)
    table = pa.table(
        {
            "sample": pa.array(np.repeat(np.arange(len(recipes), dtype=np.int64), counts)),
            "sweep": pa.array(np.concatenate([np.arange(c, dtype=np.int16) for c in counts])),
            "file": pa.array([f for r in recipes for f in r.files], pa.string()),
            "transform": pa.FixedSizeListArray.from_arrays(
                pa.array(np.concatenate([r.transforms.reshape(-1) for r in recipes])), 16
            ).cast(flat16),
            "dt": pa.array(np.concatenate([r.dt for r in recipes])),
            "filter": pa.FixedSizeListArray.from_arrays(
                pa.array(np.concatenate([np.tile(r.filter_from_file.reshape(-1), r.sweeps) for r in recipes])), 16
            ).cast(flat16),
        }
    )
    meta = {
        "format_version": LIDAR_FORMAT_VERSION,
        "root": str(lidar.root),
        "format": lidar.format,
        "sweeps": lidar.sweeps,
        "min_distance": lidar.min_distance,
        "samples": len(recipes),
        "samples_sha256": samples_sha256,
    }
    table = table.replace_schema_metadata({_META_KEY: json.dumps(meta).encode()})
    path = Path(out) / LIDAR_NAME
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


class LidarIndex:
    """A cache's ``lidar.parquet`` read back: :meth:`recipe` of sample i (O(1)), the recorded ``root``."""

    def __init__(self, path: str | Path, n_samples: int | None = None, samples_sha256: str | None = None) -> None:
        import pyarrow.parquet as pq

        self.path = Path(path)
        try:
            table = pq.read_table(self.path)
            meta: dict[str, Any] = json.loads((table.schema.metadata or {})[_META_KEY])
            sample = table.column("sample").to_numpy()
            self.files: list[str] = table.column("file").to_pylist()
            self.transforms = _matrices(table.column("transform"))
            self.filters = _matrices(table.column("filter"))
            self.dt = table.column("dt").to_numpy().astype(np.float64)
        except Exception as exc:  # pyarrow and json raise many kinds on a damaged file
            raise CacheError(f"{self.path} is unreadable ({type(exc).__name__}); rebuild with --lidar") from None
        if meta.get("format_version") != LIDAR_FORMAT_VERSION:
            raise CacheError(f"{self.path} is of LiDAR format {meta.get('format_version')}, not {LIDAR_FORMAT_VERSION}")
        self.meta = meta
        self.root = Path(meta["root"])
        self.format: str = meta["format"]
        self.min_distance = float(meta["min_distance"])
        n = int(meta["samples"])
        if samples_sha256 is not None and meta.get("samples_sha256") != samples_sha256:
            raise CacheError(f"{self.path} is of other samples than its cache; rebuild with --lidar")
        if n_samples is not None and n != n_samples:
            raise CacheError(f"{self.path} has recipes of {n} samples, the cache {n_samples}; rebuild with --lidar")
        if len(sample) and (np.any(np.diff(sample) < 0) or sample[-1] >= n or sample[0] < 0):
            raise CacheError(f"{self.path}: its sample column is not sorted sample indices")
        self.starts = np.searchsorted(sample, np.arange(n + 1))
        if np.any(np.diff(self.starts) == 0):
            raise CacheError(f"{self.path}: sample {int(np.flatnonzero(np.diff(self.starts) == 0)[0])} has no sweep")

    def __len__(self) -> int:
        return len(self.starts) - 1

    def recipe(self, i: int) -> LidarRecipe:
        lo, hi = int(self.starts[i]), int(self.starts[i + 1])
        return LidarRecipe(
            tuple(self.files[lo:hi]), self.transforms[lo:hi], self.dt[lo:hi], self.min_distance, self.format,
            self.filters[lo],
        )  # fmt: skip

    def all_files(self) -> list[str]:
        """Every distinct sweep file, sorted."""
        return sorted(set(self.files))


def _matrices(column: Any) -> np.ndarray:
    import pyarrow as pa

    flat = pa.concat_arrays(column.chunks) if column.num_chunks != 1 else column.chunk(0)
    return flat.flatten().to_numpy().reshape(-1, 4, 4)


def lidar_problem(root: Path, n_samples: int, samples_sha256: str | None = None) -> str | None:
    """Why a cache's ``lidar.parquet`` is unreadable or names sweep files that are gone, or ``None``
    (also ``None`` for a cache without LiDAR)."""
    path = root / LIDAR_NAME
    if not path.exists():
        return None
    try:
        index = LidarIndex(path, n_samples, samples_sha256)
    except CacheError as exc:
        return str(exc)
    missing = [f for f in index.all_files() if not (index.root / f).is_file()]
    if missing:
        return (
            f"{LIDAR_NAME}: {len(missing)} of its {len(index.all_files())} sweep files are missing under "
            f"{index.root} (first {missing[0]}): restore them, or rebuild with --lidar where the dataset is now"
        )
    return None


def describe(lidar: CacheLidar | Sequence[LidarRecipe]) -> str:
    """'N sweeps of M samples' for messages."""
    recipes = lidar.recipes if isinstance(lidar, CacheLidar) else lidar
    return f"{sum(r.sweeps for r in recipes)} sweep files of {len(recipes)} samples"
