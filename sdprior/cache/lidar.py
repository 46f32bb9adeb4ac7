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

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..sensors.recipe import LidarRecipe
from .layout import LIDAR_NAME
from .samples import CacheSamples
from .side_tables import (
    SideTable,
    av2_sample,
    fixed_matrices,
    missing_files,
    missing_files_error,
    no_sensor_data,
    square_matrices,
)

LIDAR_FORMAT_VERSION = 1
LIDAR_TABLE = SideTable(LIDAR_NAME, b"sdprior_lidar", LIDAR_FORMAT_VERSION, "LiDAR", "recipes", "rebuild with --lidar")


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
            log_id, stamp = av2_sample(sample_id, logs, root)
            if log_id not in poses:
                poses[log_id] = av2_city_from_ego(logs[log_id])
            recipes.append(av2_recipe(logs[log_id], stamp, sweeps, min_distance, root=root, poses=poses[log_id]))
        file_format = "av2"
    else:
        raise no_sensor_data("lidar needs samples of a dataset with sweep files", source)
    lidar = CacheLidar(root, file_format, int(sweeps), float(min_distance), recipes)
    missing = missing_sweep_files(lidar)
    if missing:
        raise missing_files_error("LiDAR sweep file", "sweep files", missing)
    return lidar


def missing_sweep_files(lidar: CacheLidar, root: Path | None = None) -> list[Path]:
    """Sweep files of the recipes that are not under ``root`` (default: the recorded root)."""
    base = lidar.root if root is None else root
    return missing_files(base, (f for r in lidar.recipes for f in r.files))


def write_lidar(out: str | Path, lidar: CacheLidar, samples_sha256: str) -> Path:
    """Write ``<out>/lidar.parquet`` atomically (replacing an older one) and return its path."""
    import pyarrow as pa

    recipes = lidar.recipes
    counts = np.array([r.sweeps for r in recipes], dtype=np.int64)
    table = pa.table(
        {
            "sample": pa.array(np.repeat(np.arange(len(recipes), dtype=np.int64), counts)),
            "sweep": pa.array(np.concatenate([np.arange(c, dtype=np.int16) for c in counts])),
            "file": pa.array([f for r in recipes for f in r.files], pa.string()),
            "transform": fixed_matrices([r.transforms for r in recipes], 16),
            "dt": pa.array(np.concatenate([r.dt for r in recipes])),
            "filter": fixed_matrices([np.tile(r.filter_from_file.reshape(-1), r.sweeps) for r in recipes], 16),
        }
    )
    meta = {
        "root": str(lidar.root),
        "format": lidar.format,
        "sweeps": lidar.sweeps,
        "min_distance": lidar.min_distance,
        "samples": len(recipes),
        "samples_sha256": samples_sha256,
    }
    return LIDAR_TABLE.write(out, table, meta)


class LidarIndex:
    """A cache's ``lidar.parquet`` read back: :meth:`recipe` of sample i (O(1)), the recorded ``root``."""

    def __init__(self, path: str | Path, n_samples: int | None = None, samples_sha256: str | None = None) -> None:
        self.path = Path(path)
        with LIDAR_TABLE.reading(self.path):
            table, meta = LIDAR_TABLE.load(self.path)
            sample = table.column("sample").to_numpy()
            self.files: list[str] = table.column("file").to_pylist()
            self.transforms = square_matrices(table.column("transform"), 4)
            self.filters = square_matrices(table.column("filter"), 4)
            self.dt = table.column("dt").to_numpy().astype(np.float64)
        LIDAR_TABLE.check_version(self.path, meta)
        self.meta = meta
        self.root = Path(meta["root"])
        self.format: str = meta["format"]
        self.min_distance = float(meta["min_distance"])
        self.starts = LIDAR_TABLE.sample_starts(self.path, meta, sample, n_samples, samples_sha256, row="sweep")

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


def lidar_problem(root: Path, n_samples: int, samples_sha256: str | None = None) -> str | None:
    """Why a cache's ``lidar.parquet`` is unreadable or names sweep files that are gone, or ``None``
    (also ``None`` for a cache without LiDAR)."""
    return LIDAR_TABLE.problem(root, lambda path: LidarIndex(path, n_samples, samples_sha256), "sweep files")


def describe(lidar: CacheLidar | Sequence[LidarRecipe]) -> str:
    """'N sweeps of M samples' for messages."""
    recipes = lidar.recipes if isinstance(lidar, CacheLidar) else lidar
    return f"{sum(r.sweeps for r in recipes)} sweep files of {len(recipes)} samples"
