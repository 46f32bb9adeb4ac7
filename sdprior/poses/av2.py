"""Argoverse 2 sensor-log poses: ``city_SE3_egovehicle.feather`` -> (x, y, yaw_deg) in the city frame.

A log directory ``<root>/<split>/<log_id>/`` holds ``city_SE3_egovehicle.feather`` (timestamp_ns,
qw, qx, qy, qz, tx_m, ty_m, tz_m: the ego vehicle -> city rigid transform) and
``map/log_map_archive_<log_id>____<CITY>_city_<n>.json``, whose name tells the city code (an Argoverse 2
city of the registry, :mod:`sdprior.cities`; parsed by :func:`sdprior.hdmap.av2.find_archive`). Poses
are city-frame x east, y north (metres) and the yaw of the ego x axis (degrees counter-clockwise from
east); timestamps are int64 nanoseconds, sorted. Optional lidar sweeps ``sensors/lidar/<ns>.feather``
give the 10 Hz sample times (:meth:`AV2Log.sweep_timestamps`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import DatasetError, HDMapError, first_line
from .poseset import PoseSet
from .quaternion import quaternion_norms, yaw_deg_from_quaternion

POSES_FILE = "city_SE3_egovehicle.feather"
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


class AV2Log:
    """One Argoverse 2 log: its id, city code, pose timestamps (ns) and poses (N, 3), read lazily.

    A :class:`~sdprior.poses.poseset.PoseSource` keyed by timestamp (int ns): one sample per pose row;
    :meth:`sweep_timestamps` gives the lidar sweep times to sample at instead.

    ``pose_at``/``poses_at`` look poses up by timestamp: exact match by default; with
    ``tolerance_ns > 0`` the nearest pose within that many nanoseconds (ties: the earlier one).
    Duplicate timestamps in the feather keep their first row.
    """

    def __init__(self, log_dir: str | Path) -> None:
        self.log_dir = Path(log_dir)
        if not self.log_dir.is_dir():
            raise DatasetError(f"Argoverse 2 log directory not found: {self.log_dir}")
        self.poses_file = self.log_dir / POSES_FILE
        if not self.poses_file.is_file():
            raise DatasetError(f"{self.log_dir} is not an Argoverse 2 log directory: it has no {POSES_FILE}")
        from ..hdmap.av2 import find_archive

        try:
            self.map_archive, self.city = find_archive(self.log_dir)
        except HDMapError as exc:
            raise DatasetError(f"log {self.log_id}: {first_line(exc)}") from None

    @property
    def log_id(self) -> str:
        """The log id (the directory name)."""
        return self.log_dir.name

    def __repr__(self) -> str:
        return f"AV2Log({self.log_id!r}, city={self.city!r})"

    @cached_property
    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        import pyarrow as pa
        import pyarrow.feather as feather

        try:
            table = feather.read_table(self.poses_file)
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(f"{self.poses_file} is not a readable feather file: {first_line(exc)}") from None
        missing = [c for c in POSE_COLUMNS if c not in table.column_names]
        if missing:
            raise DatasetError(f"{self.poses_file.name} of log {self.log_id} lacks column(s) {', '.join(missing)}")
        if table.num_rows == 0:
            raise DatasetError(f"{self.poses_file.name} of log {self.log_id} has no poses")
        col = {c: table.column(c).to_numpy() for c in POSE_COLUMNS}
        timestamps = col["timestamp_ns"].astype(np.int64)
        quats = np.stack([col[c] for c in ("qw", "qx", "qy", "qz")], axis=1).astype(np.float64)
        poses = np.stack(
            [col["tx_m"].astype(np.float64), col["ty_m"].astype(np.float64), yaw_deg_from_quaternion(quats)], axis=1
        )
        bad = np.flatnonzero(~np.isfinite(poses).all(axis=1) | (quaternion_norms(quats) < 1e-6))
        if bad.size:
            raise DatasetError(
                f"{self.poses_file.name} of log {self.log_id}: row {bad[0]} (timestamp {timestamps[bad[0]]}) "
                "has a non-finite position or a zero quaternion"
            )
        order = np.argsort(timestamps, kind="stable")
        timestamps, poses = timestamps[order], poses[order]
        first = np.concatenate([[True], np.diff(timestamps) != 0])
        return timestamps[first], poses[first]

    @property
    def timestamps(self) -> np.ndarray:
        """Pose timestamps, int64 nanoseconds, sorted and unique, (N,)."""
        return self._table[0]

    @property
    def poses(self) -> np.ndarray:
        """Poses (N, 3) float64: city x, y (metres), yaw (degrees CCW from east), in timestamp order."""
        return self._table[1]

    def __len__(self) -> int:
        return len(self.timestamps)

    def sweep_timestamps(self) -> np.ndarray:
        """Lidar sweep times, int64 nanoseconds, sorted (N,): ``sensors/lidar/<timestamp_ns>.feather``.

        Logs without ``sensors/lidar/`` sweeps give every pose timestamp (:attr:`timestamps`).
        """
        lidar_dir = self.log_dir / "sensors" / "lidar"
        sweeps = sorted(int(p.stem) for p in lidar_dir.glob("*.feather") if p.stem.isdigit())
        return np.asarray(sweeps, dtype=np.int64) if sweeps else self.timestamps

    def sample_ids(self) -> list[str]:
        """Id of every pose row, ``<log_id>_<timestamp_ns>``, in timestamp order."""
        return [f"{self.log_id}_{int(t)}" for t in self.timestamps]

    def indices_at(self, timestamps_ns: Sequence[int] | np.ndarray, tolerance_ns: int = 0) -> np.ndarray:
        """Row of each timestamp (see the class docstring); :class:`DatasetError` naming the nearest otherwise."""
        query = np.atleast_1d(np.asarray(timestamps_ns))
        if query.size and not np.issubdtype(query.dtype, np.integer):
            raise DatasetError("Argoverse 2 timestamps must be integers (nanoseconds)")
        query = query.astype(np.int64)
        ts = self.timestamps
        right = np.clip(np.searchsorted(ts, query), 0, len(ts) - 1)
        left = np.clip(right - 1, 0, len(ts) - 1)
        # int64 differences: exact for real timestamps (no float rounding of 1e18 ns values)
        d_left, d_right = np.abs(query - ts[left]), np.abs(ts[right] - query)
        nearest = np.where(d_left <= d_right, left, right)
        gap = np.minimum(d_left, d_right)
        bad = np.flatnonzero(gap > tolerance_ns)
        if bad.size:
            t, near = int(query[bad[0]]), int(ts[nearest[bad[0]]])
            within = f" within {tolerance_ns} ns" if tolerance_ns else ""
            more = f" ({bad.size} of {query.size} timestamps have no pose{within})" if bad.size > 1 else ""
            raise DatasetError(
                f"log {self.log_id} has no pose at timestamp {t}{within}; nearest is {near} "
                f"({_signed_duration(near - t)}; {len(ts)} poses from {ts[0]} to {ts[-1]}){more}"
            )
        return nearest

    def pose_at(self, timestamp_ns: int, tolerance_ns: int = 0) -> np.ndarray:
        """The pose (3,) at ``timestamp_ns`` (exact, or nearest within ``tolerance_ns``)."""
        return self.poses[self.indices_at([timestamp_ns], tolerance_ns)[0]].copy()

    def poses_at(self, timestamps_ns: Sequence[int] | np.ndarray, tolerance_ns: int = 0) -> np.ndarray:
        """Poses (N, 3) at the given timestamps (exact, or nearest within ``tolerance_ns``)."""
        return self.poses[self.indices_at(timestamps_ns, tolerance_ns)]

    def pose_set(self, timestamps_ns: Sequence[int] | np.ndarray | None = None, tolerance_ns: int = 0) -> PoseSet:
        """A :class:`PoseSet` of the given timestamps (default: all), ids ``<log_id>_<timestamp_ns>``."""
        if timestamps_ns is None:
            rows = np.arange(len(self))
        else:
            rows = self.indices_at(timestamps_ns, tolerance_ns)
        ids = [f"{self.log_id}_{int(t)}" for t in self.timestamps[rows]]
        return PoseSet(self.poses[rows], [self.city] * len(rows), ids)


def _signed_duration(ns: int) -> str:
    """A signed time difference in ns, ms or s, whichever reads best."""
    if abs(ns) < 1_000_000:
        return f"{ns:+d} ns"
    if abs(ns) < 1_000_000_000:
        return f"{ns / 1e6:+.3f} ms"
    return f"{ns / 1e9:+.3f} s"


def is_av2_log_dir(path: str | Path) -> bool:
    """Whether ``path`` is a directory holding ``city_SE3_egovehicle.feather``."""
    return (Path(path) / POSES_FILE).is_file()


def find_av2_log_dirs(root: str | Path) -> list[Path]:
    """Log directories at ``root`` itself, ``<root>/<log_id>/`` or ``<root>/<split>/<log_id>/``, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"Argoverse 2 dataset root not found: {root}")
    if is_av2_log_dir(root):
        return [root]
    logs: list[Path] = []
    for child in sorted(p for p in root.iterdir() if p.is_dir()):
        if is_av2_log_dir(child):
            logs.append(child)
        else:
            logs.extend(sorted(g for g in child.iterdir() if g.is_dir() and is_av2_log_dir(g)))
    if not logs:
        raise DatasetError(
            f"no Argoverse 2 log under {root} (looked for <log_id>/{POSES_FILE} and <split>/<log_id>/{POSES_FILE})"
        )
    return logs


def iter_av2_logs(root: str | Path) -> Iterator[AV2Log]:
    """The logs under a dataset root (see :func:`find_av2_log_dirs`); raises at once if there is none."""
    return (AV2Log(path) for path in find_av2_log_dirs(root))
