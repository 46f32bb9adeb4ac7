"""`LidarRecipe`: what a loader needs to read one sample's points from the raw sweep files, without the
dataset's tables -- and :func:`read_recipe`, which reads them.

A recipe holds, per sweep (current sweep first, then older ones): the file path relative to a dataset
root, the 4x4 transform from the file's frame into the sample's ego frame, and dt = t_sample - t_sweep
(seconds, >= 0); and for the whole sample the ``min_distance`` filter and the frame it is tested in.

The ``min_distance`` filter is the nuScenes devkit's ``remove_close`` (what HDMapNet/P-MapNet apply): a
point is dropped when ``|x| < min_distance and |y| < min_distance`` in the filter frame (a square, not a
disc), before it is transformed. ``filter_from_file`` maps a file's points into that frame: the identity
for nuScenes (files are in the sensor frame); for Argoverse 2 (files in the ego frame) the ego -> up_lidar
transform where the log has ``calibration/egovehicle_SE3_sensor.feather``, else the identity (the box is
then centred on the ego origin, the rear axle), see :mod:`sdprior.sensors.lidar`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..errors import ConfigError, DatasetError
from .pointfiles import read_sweep_file

#: the sweep-file formats a recipe can name
FORMATS = ("nuscenes", "av2")
_IDENTITY = np.eye(4)


@dataclass(frozen=True, eq=False)
class LidarRecipe:
    """One sample's sweeps (see the module docstring).

    ``files``: paths relative to the dataset root (POSIX separators); ``transforms`` (S, 4, 4) float64,
    file frame -> the sample's ego frame (x forward, y left, z up, metres); ``dt`` (S,) float64 seconds;
    ``min_distance`` metres (0 keeps every point); ``filter_from_file`` (4, 4) float64; ``format``
    ``"nuscenes"`` or ``"av2"``.
    """

    files: tuple[str, ...]
    transforms: np.ndarray
    dt: np.ndarray
    min_distance: float
    format: str
    filter_from_file: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        files = tuple(str(f) for f in self.files)
        transforms = np.asarray(self.transforms, dtype=np.float64).reshape(-1, 4, 4)
        dt = np.asarray(self.dt, dtype=np.float64).reshape(-1)
        filt = np.asarray(self.filter_from_file, dtype=np.float64)
        if self.format not in FORMATS:
            raise ConfigError(f"unknown LiDAR format {self.format!r} (known: {', '.join(FORMATS)})")
        if not files:
            raise ConfigError("a LiDAR recipe needs at least one sweep file")
        if len(transforms) != len(files) or len(dt) != len(files):
            raise ConfigError(
                f"a LiDAR recipe needs one transform and one dt per file: {len(files)} files, "
                f"{len(transforms)} transforms, {len(dt)} dt"
            )
        if filt.shape != (4, 4):
            raise ConfigError(f"filter_from_file must be 4x4, not {filt.shape}")
        if not (np.isfinite(transforms).all() and np.isfinite(dt).all() and np.isfinite(filt).all()):
            raise ConfigError("a LiDAR recipe's transforms and dt must be finite")
        if (dt < 0).any():
            raise ConfigError(f"a LiDAR recipe's dt must be >= 0 (t_sample - t_sweep), got {dt.min()}")
        if not (np.isfinite(self.min_distance) and self.min_distance >= 0):
            raise ConfigError(f"min_distance must be a finite number of metres >= 0, not {self.min_distance}")
        object.__setattr__(self, "files", files)
        object.__setattr__(self, "transforms", transforms)
        object.__setattr__(self, "dt", dt)
        object.__setattr__(self, "filter_from_file", filt)
        object.__setattr__(self, "min_distance", float(self.min_distance))

    @property
    def sweeps(self) -> int:
        """How many sweeps the recipe reads."""
        return len(self.files)

    def paths(self, root: str | Path) -> list[Path]:
        """The sweep files under a dataset root."""
        return [Path(root) / f for f in self.files]

    def missing_files(self, root: str | Path) -> list[Path]:
        """Sweep files that are not there under ``root``."""
        return [p for p in self.paths(root) if not p.is_file()]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LidarRecipe):
            return NotImplemented
        return (
            self.files == other.files
            and self.format == other.format
            and self.min_distance == other.min_distance
            and np.array_equal(self.transforms, other.transforms)
            and np.array_equal(self.dt, other.dt)
            and np.array_equal(self.filter_from_file, other.filter_from_file)
        )

    __hash__ = None  # type: ignore[assignment]


def keep_far(points: np.ndarray, min_distance: float, filter_from_file: npt.ArrayLike) -> np.ndarray:
    """Boolean mask of the points (N, >=3) outside the square ``|x| < d and |y| < d`` of the filter frame."""
    if min_distance <= 0:
        return np.ones(len(points), dtype=bool)
    mat = np.asarray(filter_from_file, dtype=np.float64)
    if np.array_equal(mat, _IDENTITY):
        x, y = points[:, 0], points[:, 1]
    else:
        xy = points[:, :3] @ mat[:2, :3].T.astype(np.float32) + mat[:2, 3].astype(np.float32)
        x, y = xy[:, 0], xy[:, 1]
    return ~((np.abs(x) < min_distance) & (np.abs(y) < min_distance))


def assemble(sweeps: Sequence[np.ndarray], recipe: LidarRecipe) -> np.ndarray:
    """(N, 5) float32 of raw (N_i, 4) sweeps in the recipe's order: filtered, transformed, dt appended.

    The transforms are composed in float64 (the recipe's) and applied in float32: the result's rounding
    (~1e-5 m at 100 m) is far below the sensors' own resolution (float16 in Argoverse 2), and it keeps
    one 100k-point sweep at a few milliseconds.
    """
    kept = []
    for raw in sweeps:
        keep = keep_far(raw, recipe.min_distance, recipe.filter_from_file)
        kept.append(raw if keep.all() else raw[keep])
    out = np.empty((sum(len(k) for k in kept), 5), dtype=np.float32)
    start = 0
    for points, transform, dt in zip(kept, recipe.transforms, recipe.dt, strict=True):
        part = out[start : start + len(points)]
        start += len(points)
        if np.array_equal(transform, _IDENTITY):
            part[:, :3] = points[:, :3]
        else:
            np.matmul(points[:, :3], transform[:3, :3].T.astype(np.float32), out=part[:, :3])
            part[:, :3] += transform[:3, 3].astype(np.float32)
        part[:, 3] = points[:, 3]
        part[:, 4] = dt
    return out


def read_recipe(recipe: LidarRecipe, root: str | Path) -> np.ndarray:
    """The sample's points (N, 5) float32 -- x, y, z (metres, the sample's ego frame: x forward, y left,
    z up), intensity (0..255), dt (seconds) -- read from the sweep files under ``root``; current sweep first.

    :class:`DatasetError` for a missing sweep file, :class:`~sdprior.errors.InputFileError` for a bad one.
    """
    missing = recipe.missing_files(root)
    if missing:
        more = f" (and {len(missing) - 1} more of its {recipe.sweeps} sweep files)" if len(missing) > 1 else ""
        raise DatasetError(f"LiDAR sweep file not found: {missing[0]}{more}")
    return assemble([read_sweep_file(p, recipe.format) for p in recipe.paths(root)], recipe)
