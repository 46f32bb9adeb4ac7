"""nuScenes sensor tables: sample_data of some channels with their calibrated_sensor and ego_pose, as SE(3).

One layer for every sensor (LiDAR today, cameras later): :class:`NuScenesSensorTables` streams
``sample_data.json`` / ``ego_pose.json`` (hundreds of MB in v1.0-trainval) once with ``ijson`` and keeps
only the rows of the requested channels (``LIDAR_TOP`` by default) and their poses, so memory stays at
tens of MB. Each :class:`SampleData` carries ``ego_from_sensor`` (its calibrated_sensor) and
``global_from_ego`` (its ego_pose) as 4x4 float64 transforms; timestamps are microseconds (nuScenes').
Frames: sensor as calibrated; ego x forward, y left, z up; global = the nuScenes map frame (x east,
y north), metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..poses.nuscenes import NuScenesPoses, _token_hint
from ..poses.nuscenes import _rows as stream_rows  # the one streaming table reader of the package
from .se3 import se3_from_quaternion

SAMPLE_DATA_FIELDS = (
    "token",
    "sample_token",
    "ego_pose_token",
    "calibrated_sensor_token",
    "timestamp",
    "is_key_frame",
    "filename",
    "prev",
)


@dataclass(frozen=True, slots=True)  # v1.0-trainval holds ~300k LIDAR_TOP rows: no per-row __dict__
class SampleData:
    """One sample_data row (a sensor file at one time): ``filename`` relative to the dataroot,
    ``timestamp`` microseconds, ``prev`` token ('' at a scene's start), and its transforms."""

    token: str
    sample_token: str
    channel: str
    timestamp: int
    is_key_frame: bool
    filename: str
    prev: str
    ego_from_sensor: np.ndarray
    global_from_ego: np.ndarray


@dataclass
class _Tables:
    rows: dict[str, SampleData]
    key_frames: dict[tuple[str, str], str]  # (sample token, channel) -> sample_data token
    samples: np.ndarray  # every sample token (str)


class NuScenesSensorTables:
    """The sample_data of ``channels`` in ``<dataroot>/<version>/`` (``version=None``: the only one there),
    read lazily on first use (see the module docstring)."""

    def __init__(
        self, dataroot: str | Path, version: str | None = None, channels: Sequence[str] = ("LIDAR_TOP",)
    ) -> None:
        meta = NuScenesPoses(dataroot, version, cache=False)  # checks the dataroot, version and tables
        self.dataroot = meta.dataroot
        self.version = meta.version
        self.table_dir = meta.table_dir
        self.channels = tuple(channels)

    def __repr__(self) -> str:
        return f"NuScenesSensorTables({str(self.dataroot)!r}, {self.version!r}, channels={self.channels})"

    @cached_property
    def _tables(self) -> _Tables:
        return _read_tables(self.table_dir, self.channels)

    def sample_tokens(self) -> list[str]:
        """Every sample token of the version (sample.json order)."""
        return self._tables.samples.tolist()

    def get(self, token: str) -> SampleData:
        """The sample_data row ``token`` (of one of the channels)."""
        row = self._tables.rows.get(token)
        if row is None:
            raise DatasetError(f"no {'/'.join(self.channels)} sample_data {token!r} in {self.table_dir}")
        return row

    def key_frame(self, sample_token: str, channel: str | None = None) -> SampleData:
        """The key-frame sample_data of a sample on ``channel`` (default: the first channel).

        :class:`DatasetError` for an unknown sample token or a sample without that key frame.
        """
        channel = channel or self.channels[0]
        tables = self._tables
        sd_token = tables.key_frames.get((sample_token, channel))
        if sd_token is not None:
            return tables.rows[sd_token]
        if sample_token not in set(tables.samples.tolist()):
            raise DatasetError(
                f"unknown sample token {sample_token!r}: not among the {len(tables.samples)} samples of "
                f"{self.version} in {self.dataroot}{_token_hint(tables.samples, str(sample_token))}"
            )
        raise DatasetError(f"sample {sample_token} has no {channel} key frame in sample_data.json ({self.version})")

    def previous(self, row: SampleData, count: int) -> list[SampleData]:
        """``row`` and up to ``count - 1`` earlier sample_data of its sensor, newest first (the ``prev``
        chain, key frames and non-key sweeps alike; shorter at the start of a scene)."""
        chain = [row]
        while len(chain) < count and chain[-1].prev:
            chain.append(self.get(chain[-1].prev))
        return chain


def _read_tables(table_dir: Path, channels: Sequence[str]) -> _Tables:
    sensor_channel = {
        tok: ch for tok, ch in stream_rows(table_dir, "sensor", ("token", "channel")) if ch in set(channels)
    }
    if not sensor_channel:
        raise DatasetError(f"{table_dir}/sensor.json has no {' or '.join(channels)} sensor")
    calib_rows = [
        row
        for row in stream_rows(table_dir, "calibrated_sensor", ("token", "sensor_token", "translation", "rotation"))
        if row[1] in sensor_channel
    ]
    calib_transforms = _transforms(table_dir, "calibrated_sensor", calib_rows)
    calibrations = {
        tok: (sensor_channel[sensor], calib_transforms[k]) for k, (tok, sensor, _, _) in enumerate(calib_rows)
    }

    raw = [row for row in stream_rows(table_dir, "sample_data", SAMPLE_DATA_FIELDS) if row[3] in calibrations]
    wanted = {row[2] for row in raw}
    pose_rows = [
        (tok, None, translation, rotation)
        for tok, translation, rotation in stream_rows(table_dir, "ego_pose", ("token", "translation", "rotation"))
        if tok in wanted
    ]
    # one vectorised conversion: ~300k poses in v1.0-trainval (a per-row numpy call would take minutes)
    pose_transforms = _transforms(table_dir, "ego_pose", pose_rows)
    pose_index = {row[0]: k for k, row in enumerate(pose_rows)}
    del pose_rows
    rows: dict[str, SampleData] = {}
    key_frames: dict[tuple[str, str], str] = {}
    for token, sample_token, ego_token, calib_token, timestamp, is_key, filename, prev in raw:
        k = pose_index.get(ego_token)
        if k is None:
            raise DatasetError(f"{table_dir}/ego_pose.json lacks ego pose {ego_token} of sample_data {token}")
        channel, ego_from_sensor = calibrations[calib_token]
        rows[token] = SampleData(
            token=token,
            sample_token=sample_token,
            channel=channel,
            timestamp=int(timestamp),
            is_key_frame=bool(is_key),
            filename=str(filename),
            prev=str(prev or ""),
            ego_from_sensor=ego_from_sensor,
            global_from_ego=pose_transforms[k],
        )
        if is_key:
            key_frames[(sample_token, channel)] = token  # a later row wins, as in the devkit's sample['data']
    samples = np.array([tok for (tok,) in stream_rows(table_dir, "sample", ("token",))], dtype=str).reshape(-1)
    return _Tables(rows, key_frames, samples)


def _transforms(table_dir: Path, table: str, rows: Sequence[tuple]) -> np.ndarray:
    """(N, 4, 4) of rows (token, _, translation [x, y, z], rotation [w, x, y, z]); one-line errors."""
    try:
        t = np.asarray([row[2] for row in rows], dtype=np.float64).reshape(len(rows), 3)
        q = np.asarray([row[3] for row in rows], dtype=np.float64).reshape(len(rows), 4)
    except (TypeError, ValueError):
        bad = next((row[0] for row in rows if not _shaped(row[2], 3) or not _shaped(row[3], 4)), "?")
        raise DatasetError(
            f"{table_dir}/{table}.json: row {bad} needs translation [x, y, z] and rotation [w, x, y, z]"
        ) from None
    ok = np.isfinite(q).all(axis=1) & np.isfinite(t).all(axis=1) & (np.linalg.norm(q, axis=1) > 1e-6)
    if not ok.all():
        bad = rows[int(np.flatnonzero(~ok)[0])][0]
        raise DatasetError(f"{table_dir}/{table}.json: row {bad} has a non-finite translation or a zero rotation")
    return se3_from_quaternion(q, t) if len(rows) else np.zeros((0, 4, 4))


def _shaped(value: object, n: int) -> bool:
    try:
        return np.asarray(value, dtype=np.float64).shape == (n,)
    except (TypeError, ValueError):
        return False
