"""LiDAR sweeps of a sample in that sample's ego frame: nuScenes and Argoverse 2, as (N, 5) float32.

Output rows are ``x, y, z, intensity, dt``: x forward, y left, z up (metres) in the ego frame at the
sample's time; intensity 0..255 (nuScenes stores it as a float, Argoverse 2 as uint8; both come out as
float32 with the same scale); dt = t_sample - t_sweep in seconds (>= 0). The current sweep comes first,
then older ones.

- **nuScenes** (as HDMapNet's ``get_lidar_data``): the sample's key-frame ``LIDAR_TOP`` sample_data and
  the ``prev`` chain before it (non-key sweeps and earlier key frames alike), at most ``sweeps`` in all
  (fewer at a scene's start); each sweep mapped sensor -> ego(t_i) (its calibrated_sensor) -> global (its
  ego_pose) -> ego(t_sample) (the key frame's ego_pose), full 3-D rotations.
- **Argoverse 2**: ``sensors/lidar/<timestamp_ns>.feather`` is already in the ego frame at its own
  timestamp; the sweep at ``timestamp_ns`` and the ``sweeps - 1`` files before it are chained with
  ``city_SE3_egovehicle.feather``: ego(t_sample) <- city <- ego(t_i).
- ``min_distance`` (default 2.2 m): the devkit's ``remove_close`` -- drop points with ``|x| < d`` and
  ``|y| < d`` in the sensor frame (the ego vehicle's own returns). nuScenes: the LIDAR_TOP frame.
  Argoverse 2 (points stored in the ego frame, from two lidars stacked on the roof at the same x, y to
  within millimetres): the up_lidar frame from ``calibration/egovehicle_SE3_sensor.feather`` for every
  point, where the log has that file; a log without it (like the test log) is filtered about the ego
  origin (the rear axle) instead, which is said in the recipe (``filter_from_file`` = identity).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatasetError
from .feather_tables import read_feather_columns
from .nuscenes_tables import NuScenesSensorTables
from .paths import relative_to_root
from .recipe import LidarRecipe, read_recipe
from .se3 import se3_from_quaternion, se3_inverse

DEFAULT_NUSCENES_SWEEPS = 3
DEFAULT_AV2_SWEEPS = 1
DEFAULT_MIN_DISTANCE = 2.2
CHANNEL = "LIDAR_TOP"

AV2_POSES_FILE = "city_SE3_egovehicle.feather"
AV2_CALIBRATION_FILE = Path("calibration") / "egovehicle_SE3_sensor.feather"
AV2_LIDAR_DIR = Path("sensors") / "lidar"
_SE3_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def check_sweep_options(sweeps: object, min_distance: object) -> tuple[int, float]:
    """``(sweeps, min_distance)`` validated: an integer >= 1 and a finite number of metres >= 0."""
    if isinstance(sweeps, bool) or not isinstance(sweeps, (int, np.integer)) or sweeps < 1:
        raise ConfigError(f"sweeps must be an integer >= 1 (the current sweep and earlier ones), not {sweeps!r}")
    try:
        distance = float(min_distance)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"min_distance must be a number of metres >= 0, not {min_distance!r}") from None
    if not (np.isfinite(distance) and distance >= 0):
        raise ConfigError(f"min_distance must be a finite number of metres >= 0, not {min_distance!r}")
    return int(sweeps), distance


# -- nuScenes ----------------------------------------------------------------------------------------


def nuscenes_recipe(
    tables: NuScenesSensorTables,
    sample_token: str,
    sweeps: int = DEFAULT_NUSCENES_SWEEPS,
    min_distance: float = DEFAULT_MIN_DISTANCE,
) -> LidarRecipe:
    """The :class:`LidarRecipe` of one nuScenes sample (paths relative to ``tables.dataroot``)."""
    sweeps, min_distance = check_sweep_options(sweeps, min_distance)
    ref = tables.key_frame(sample_token, CHANNEL)
    ego_ref_from_global = se3_inverse(ref.global_from_ego)
    chain = tables.previous(ref, sweeps)
    transforms = np.stack([ego_ref_from_global @ sd.global_from_ego @ sd.ego_from_sensor for sd in chain])
    dt = np.array([(ref.timestamp - sd.timestamp) * 1e-6 for sd in chain])
    if (dt < 0).any():
        bad = chain[int(np.argmin(dt))]
        raise DatasetError(f"sample_data {bad.token} (prev of {ref.token}) is later than the key frame it precedes")
    return LidarRecipe(tuple(sd.filename for sd in chain), transforms, dt, min_distance, "nuscenes")


def read_nuscenes_sweeps(
    dataroot: str | Path,
    version: str | None,
    sample_token: str,
    sweeps: int = DEFAULT_NUSCENES_SWEEPS,
    min_distance: float = DEFAULT_MIN_DISTANCE,
) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, dt of a nuScenes sample (see the module docstring).

    ``version=None`` picks the only version under ``dataroot``. Reads the tables each call: for many
    samples, build a :class:`NuScenesSensorTables` once and use :func:`nuscenes_recipe`.
    """
    check_sweep_options(sweeps, min_distance)
    tables = NuScenesSensorTables(dataroot, version, channels=(CHANNEL,))
    return read_recipe(nuscenes_recipe(tables, sample_token, sweeps, min_distance), tables.dataroot)


# -- Argoverse 2 -------------------------------------------------------------------------------------


def _read_se3_table(path: Path, key: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(keys (N,), transforms (N, 4, 4)) of a feather of rigid transforms (qw..qz, tx_m..tz_m)."""
    table = read_feather_columns(path, (key, *_SE3_COLUMNS), what)
    col = {c: table.column(c).to_numpy(zero_copy_only=False) for c in (key, *_SE3_COLUMNS)}
    quats = np.stack([col[c] for c in ("qw", "qx", "qy", "qz")], axis=1).astype(np.float64)
    trans = np.stack([col[c] for c in ("tx_m", "ty_m", "tz_m")], axis=1).astype(np.float64)
    if not (np.isfinite(quats).all() and np.isfinite(trans).all() and (np.linalg.norm(quats, axis=1) > 1e-6).all()):
        raise DatasetError(f"{path}: a row has a non-finite translation or a zero quaternion")
    return col[key], se3_from_quaternion(quats, trans)


def av2_city_from_ego(log_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps int64 ns sorted, city_SE3_ego (N, 4, 4) float64) of an Argoverse 2 log."""
    path = Path(log_dir) / AV2_POSES_FILE
    stamps, transforms = _read_se3_table(path, "timestamp_ns", "Argoverse 2 pose file")
    stamps = stamps.astype(np.int64)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], transforms[order]


def av2_filter_from_ego(log_dir: str | Path) -> np.ndarray:
    """ego -> up_lidar (4, 4) from the log's calibration, or the identity where it has none."""
    path = Path(log_dir) / AV2_CALIBRATION_FILE
    if not path.is_file():
        return np.eye(4)
    names, transforms = _read_se3_table(path, "sensor_name", "Argoverse 2 calibration")
    rows = [i for i, name in enumerate(names.tolist()) if name == "up_lidar"]
    if not rows:
        raise DatasetError(f"{path} has no up_lidar row (sensors: {', '.join(map(str, names.tolist()))})")
    return se3_inverse(transforms[rows[0]])


def av2_sweep_timestamps(log_dir: str | Path) -> np.ndarray:
    """Timestamps (int64 ns, sorted) of the log's ``sensors/lidar/<timestamp_ns>.feather`` files."""
    lidar_dir = Path(log_dir) / AV2_LIDAR_DIR
    stamps = sorted(int(p.name[: -len(".feather")]) for p in lidar_dir.glob("*.feather") if p.stem.isdigit())
    return np.asarray(stamps, dtype=np.int64)


def av2_recipe(
    log_dir: str | Path,
    timestamp_ns: int,
    sweeps: int = DEFAULT_AV2_SWEEPS,
    min_distance: float = DEFAULT_MIN_DISTANCE,
    root: str | Path | None = None,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
) -> LidarRecipe:
    """The :class:`LidarRecipe` of the Argoverse 2 sweep at ``timestamp_ns`` (paths relative to ``root``,
    default ``log_dir``). ``poses``: :func:`av2_city_from_ego` of the log, when the caller has it."""
    sweeps, min_distance = check_sweep_options(sweeps, min_distance)
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise DatasetError(f"Argoverse 2 log directory not found: {log_dir}")
    if isinstance(timestamp_ns, bool) or not isinstance(timestamp_ns, (int, np.integer)):
        raise ConfigError(f"timestamp_ns must be an integer number of nanoseconds, not {timestamp_ns!r}")
    stamps = av2_sweep_timestamps(log_dir)
    at = int(np.searchsorted(stamps, timestamp_ns))
    if at >= len(stamps) or stamps[at] != timestamp_ns:
        if not len(stamps):
            raise DatasetError(f"log {log_dir.name} has no lidar sweep: {log_dir / AV2_LIDAR_DIR} holds no *.feather")
        near = stamps[np.argmin(np.abs(stamps - np.int64(timestamp_ns)))]
        raise DatasetError(
            f"log {log_dir.name} has no lidar sweep at timestamp {timestamp_ns}; nearest is {near} "
            f"({(int(near) - int(timestamp_ns)) / 1e6:+.3f} ms; {len(stamps)} sweep files in {log_dir / AV2_LIDAR_DIR})"
        )
    chain = stamps[max(at - sweeps + 1, 0) : at + 1][::-1]  # newest first
    pose_stamps, city_from_ego = poses if poses is not None else av2_city_from_ego(log_dir)
    rows = np.searchsorted(pose_stamps, chain).clip(0, len(pose_stamps) - 1)
    unposed = chain[pose_stamps[rows] != chain]
    if unposed.size:
        raise DatasetError(f"log {log_dir.name}: {AV2_POSES_FILE} has no pose at sweep timestamp {unposed[0]}")
    ego_ref_from_city = se3_inverse(city_from_ego[rows[0]])
    transforms = ego_ref_from_city @ city_from_ego[rows]
    transforms[0] = np.eye(4)  # the sample's own sweep: exactly the identity (not T^-1 T rounded)
    dt = (int(chain[0]) - chain.astype(np.int64)) * 1e-9
    base = Path(root) if root is not None else log_dir
    files = tuple(relative_to_root(log_dir / AV2_LIDAR_DIR / f"{int(t)}.feather", base, "sweep file") for t in chain)
    return LidarRecipe(files, transforms, dt, min_distance, "av2", av2_filter_from_ego(log_dir))


def read_av2_sweeps(
    log_dir: str | Path,
    timestamp_ns: int,
    sweeps: int = DEFAULT_AV2_SWEEPS,
    min_distance: float = DEFAULT_MIN_DISTANCE,
) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, dt of the Argoverse 2 sweep at ``timestamp_ns`` and the
    ``sweeps - 1`` before it (see the module docstring)."""
    return read_recipe(av2_recipe(log_dir, timestamp_ns, sweeps, min_distance), log_dir)
