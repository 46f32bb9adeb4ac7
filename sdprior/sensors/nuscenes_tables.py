"""nuScenes sensor tables: sample_data of some channels with their calibrated_sensor and ego_pose, as SE(3).

One layer for every sensor (LiDAR today, cameras later): :class:`NuScenesSensorTables` streams
``sample_data.json`` / ``ego_pose.json`` (hundreds of MB in v1.0-trainval) once with ``ijson`` and keeps
only the rows of the requested channels (``LIDAR_TOP`` by default) and their poses (measured on a
synthetic table of 300k LIDAR_TOP rows, about v1.0-trainval's count: 20 s and 0.6 GB peak on the first
read, 7 s and 0.4 GB from the index cache; see :class:`NuScenesSensorTables`). Each :class:`SampleData` carries ``ego_from_sensor`` (its calibrated_sensor) and
``global_from_ego`` (its ego_pose) as 4x4 float64 transforms; timestamps are microseconds (nuScenes').
For camera channels (``CAM_*``) a row also carries ``camera_intrinsic`` (3x3 float64, pixels: its
calibrated_sensor's) and the image ``width`` / ``height`` (pixels, sample_data's); rows of the other
channels hold zeros there.
Frames: sensor as calibrated; ego x forward, y left, z up; global = the nuScenes map frame (x east,
y north), metres.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import DatasetError, OutputError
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


_NO_INTRINSIC = np.zeros((3, 3))
_NO_INTRINSIC.flags.writeable = False


@dataclass(frozen=True, slots=True, eq=False)  # ~300k LIDAR_TOP rows in v1.0-trainval: no per-row __dict__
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
    camera_intrinsic: np.ndarray  # (3, 3) pixels; zeros for a non-camera channel
    width: int  # image pixels (cameras; 0 otherwise)
    height: int


def is_camera_channel(channel: str) -> bool:
    """Whether a nuScenes channel is a camera (``CAM_*``): its rows carry intrinsics and image sizes."""
    return channel.startswith("CAM_")


#: bumped when the cached index's layout changes (2: camera intrinsics and image sizes)
_INDEX_FORMAT = 2
#: the columns of the cached index (see :class:`_Columns`)
_COLUMNS = (
    "token", "sample_token", "channel", "timestamp", "is_key", "filename", "prev", "calib", "pose",
    "calib_transforms", "samples", "calib_intrinsics", "width", "height",
)  # fmt: skip


@dataclass
class _Columns:
    """The rows of the channels as arrays: what is read from the tables, and what the index cache holds."""

    token: np.ndarray  # (N,) bytes
    sample_token: np.ndarray  # (N,) bytes
    channel: np.ndarray  # (N,) int8, into the channels
    timestamp: np.ndarray  # (N,) int64 microseconds
    is_key: np.ndarray  # (N,) bool
    filename: np.ndarray  # (N,) bytes
    prev: np.ndarray  # (N,) bytes
    calib: np.ndarray  # (N,) int32, into calib_transforms
    pose: np.ndarray  # (N, 4, 4) float64 global_from_ego
    calib_transforms: np.ndarray  # (K, 4, 4) float64 ego_from_sensor
    samples: np.ndarray  # (S,) bytes: every sample token
    calib_intrinsics: np.ndarray  # (K, 3, 3) float64 camera_intrinsic (zeros for non-camera sensors)
    width: np.ndarray  # (N,) int32 image pixels (0 for non-camera rows)
    height: np.ndarray  # (N,) int32


@dataclass
class _Tables:
    rows: dict[str, SampleData]
    key_frames: dict[tuple[str, str], str]  # (sample token, channel) -> sample_data token
    samples: np.ndarray  # every sample token (str)


class NuScenesSensorTables:
    """The sample_data of ``channels`` in ``<dataroot>/<version>/`` (``version=None``: the only one there),
    read lazily on first use (see the module docstring).

    The rows read are cached under ``<sdprior data dir>/cache/nuscenes-sensors/`` (keyed by the tables'
    paths, sizes and modification times, and the channels), so a second reader of v1.0-trainval loads
    them in seconds instead of streaming the tables again; ``cache=False`` turns that off.
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        channels: Sequence[str] = ("LIDAR_TOP",),
        cache: bool = True,
    ) -> None:
        meta = NuScenesPoses(dataroot, version, cache=False)  # checks the dataroot, version and tables
        self.dataroot = meta.dataroot
        self.version = meta.version
        self.table_dir = meta.table_dir
        self.channels = tuple(channels)
        self.cache = cache

    def __repr__(self) -> str:
        return f"NuScenesSensorTables({str(self.dataroot)!r}, {self.version!r}, channels={self.channels})"

    @cached_property
    def _tables(self) -> _Tables:
        cache_file = _cache_file(self.table_dir, self.channels) if self.cache else None
        columns = _load_cached(cache_file) if cache_file is not None else None
        if columns is None:
            columns = _read_columns(self.table_dir, self.channels)
            if cache_file is not None:
                _save_cached(cache_file, columns)
        return _tables_of(columns, self.channels)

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


def _read_columns(table_dir: Path, channels: Sequence[str]) -> _Columns:
    sensor_channel = {
        tok: ch for tok, ch in stream_rows(table_dir, "sensor", ("token", "channel")) if ch in set(channels)
    }
    if not sensor_channel:
        raise DatasetError(f"{table_dir}/sensor.json has no {' or '.join(channels)} sensor")
    cameras = any(is_camera_channel(ch) for ch in channels)  # only then are intrinsics and sizes read
    calib_fields = ("token", "sensor_token", "translation", "rotation") + (("camera_intrinsic",) if cameras else ())
    every_calib: set[str] = set()  # of every sensor: a camera row naming none of them has no calibration
    calib_rows = []
    for row in stream_rows(table_dir, "calibrated_sensor", calib_fields):
        every_calib.add(row[0])
        if row[1] in sensor_channel:
            calib_rows.append(row)
    calib_transforms = _transforms(table_dir, "calibrated_sensor", calib_rows)
    calib_intrinsics = np.zeros((len(calib_rows), 3, 3))
    for c, row in enumerate(calib_rows):
        if cameras and is_camera_channel(sensor_channel[row[1]]):
            calib_intrinsics[c] = _intrinsic(table_dir, row[0], row[4])
    calib_index = {row[0]: k for k, row in enumerate(calib_rows)}
    calib_channel = np.array([list(channels).index(sensor_channel[row[1]]) for row in calib_rows], dtype=np.int8)

    data_fields = SAMPLE_DATA_FIELDS + (("width", "height") if cameras else ())
    raw = [row for row in stream_rows(table_dir, "sample_data", data_fields) if row[3] in calib_index or (
        cameras and row[3] not in every_calib and _uncalibrated_camera(table_dir, row, channels)
    )]  # fmt: skip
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
    poses = np.empty(len(raw), dtype=np.int64)
    for i, (token, _, ego_token, *_rest) in enumerate(raw):
        k = pose_index.get(ego_token)
        if k is None:
            raise DatasetError(f"{table_dir}/ego_pose.json lacks ego pose {ego_token} of sample_data {token}")
        poses[i] = k
    calib = np.array([calib_index[row[3]] for row in raw], dtype=np.int32)
    samples = [tok for (tok,) in stream_rows(table_dir, "sample", ("token",))]
    return _Columns(
        token=_bytes([row[0] for row in raw]),
        sample_token=_bytes([row[1] for row in raw]),
        channel=calib_channel[calib] if len(calib) else np.zeros(0, dtype=np.int8),
        timestamp=np.array([int(row[4]) for row in raw], dtype=np.int64),
        is_key=np.array([bool(row[5]) for row in raw], dtype=bool),
        filename=_bytes([str(row[6]) for row in raw]),
        prev=_bytes([str(row[7] or "") for row in raw]),
        calib=calib,
        pose=pose_transforms[poses] if len(raw) else np.zeros((0, 4, 4)),
        calib_transforms=calib_transforms,
        samples=_bytes(samples),
        calib_intrinsics=calib_intrinsics,
        width=np.array([int(row[8] or 0) if cameras else 0 for row in raw], dtype=np.int32),
        height=np.array([int(row[9] or 0) if cameras else 0 for row in raw], dtype=np.int32),
    )


def _uncalibrated_camera(table_dir: Path, row: tuple, channels: Sequence[str]) -> bool:
    """False for a sample_data row of another channel; :class:`DatasetError` for one of a requested
    camera (its ``samples/<CHANNEL>/`` or ``sweeps/<CHANNEL>/`` folder) whose calibrated_sensor is absent."""
    parts = str(row[6]).split("/")
    channel = parts[1] if len(parts) > 2 else ""
    if channel in channels and is_camera_channel(channel):
        raise DatasetError(
            f"{table_dir}/sample_data.json: {channel} sample_data {row[0]} names calibrated_sensor {row[3]}, "
            "which calibrated_sensor.json lacks (a camera without calibration)"
        )
    return False


def _intrinsic(table_dir: Path, token: str, value: object) -> np.ndarray:
    """The 3x3 camera_intrinsic of a camera's calibrated_sensor row; one-line error if it is not one."""
    try:
        k = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        k = np.zeros(0)
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise DatasetError(
            f"{table_dir}/calibrated_sensor.json: camera row {token} has no usable camera_intrinsic "
            f"(a 3x3 matrix with positive focal lengths, pixels), got {value!r}"
        )
    return k


def _bytes(values: Sequence[str]) -> np.ndarray:
    """A fixed-width bytes array (UTF-8): a quarter of numpy's str arrays for ASCII tokens and file names."""
    return np.array([v.encode() for v in values], dtype=bytes) if values else np.zeros(0, dtype="S1")


def _texts(values: np.ndarray) -> list[str]:
    return [v.decode() for v in values.tolist()]


def _tables_of(columns: _Columns, channels: Sequence[str]) -> _Tables:
    """The row objects of the columns (ego_from_sensor arrays shared per calibration)."""
    rows: dict[str, SampleData] = {}
    key_frames: dict[tuple[str, str], str] = {}
    fields = zip(
        _texts(columns.token),
        _texts(columns.sample_token),
        columns.channel.tolist(),
        columns.timestamp.tolist(),
        columns.is_key.tolist(),
        _texts(columns.filename),
        _texts(columns.prev),
        columns.calib.tolist(),
        columns.pose,
        columns.width.tolist(),
        columns.height.tolist(),
        strict=True,
    )
    intrinsics = [None if not k.any() else k for k in columns.calib_intrinsics]
    for token, sample_token, channel, timestamp, is_key, filename, prev, calib, pose, width, height in fields:
        name = channels[channel]
        intrinsic = intrinsics[calib]
        rows[token] = SampleData(
            token, sample_token, name, timestamp, is_key, filename, prev, columns.calib_transforms[calib], pose,
            _NO_INTRINSIC if intrinsic is None else intrinsic, width, height,
        )  # fmt: skip
        if is_key:
            key_frames[(sample_token, name)] = token  # a later row wins, as in the devkit's sample['data']
    return _Tables(rows, key_frames, np.array(_texts(columns.samples), dtype=str).reshape(-1))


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


# -- index cache (as sdprior.poses.nuscenes does for poses) -------------------------------------------


def _cache_file(table_dir: Path, channels: Sequence[str]) -> Path | None:
    from ..settings import data_dir

    try:
        stats = []
        for name in ("sensor", "calibrated_sensor", "sample_data", "ego_pose", "sample"):
            st = (table_dir / f"{name}.json").stat()
            stats.append([name, st.st_size, st.st_mtime_ns])
    except OSError:
        return None
    key = json.dumps([_INDEX_FORMAT, str(table_dir.resolve()), list(channels), stats])
    return data_dir() / "cache" / "nuscenes-sensors" / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.npz"


def _load_cached(path: Path) -> _Columns | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return _Columns(**{name: data[name] for name in _COLUMNS})
    except Exception:  # a damaged or outdated cache file is rebuilt, never an error
        return None


def _save_cached(path: Path, columns: _Columns) -> None:
    from ..atomicio import atomic_path

    try:
        with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, **{name: getattr(columns, name) for name in _COLUMNS})
    except (OutputError, OSError):  # the cache only saves time: a read-only data dir is fine
        pass
