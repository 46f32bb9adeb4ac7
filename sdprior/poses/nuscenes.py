"""nuScenes sample poses: ``<dataroot>/<version>/*.json`` -> (x, y, yaw_deg) and location per sample.

A sample's pose is the ego pose of its key-frame ``LIDAR_TOP`` sample_data (as HDMapNet and P-MapNet
take it): sample_data rows with ``is_key_frame`` whose calibrated_sensor belongs to the sensor of
channel ``LIDAR_TOP``, then ego_pose ``translation`` [x, y, z] (metres, nuScenes map frame: x east,
y north) and ``rotation`` [w, x, y, z], whose yaw (degrees CCW from east) is that of the rotated x axis
(the devkit's ``quaternion_yaw``). The location (map name, e.g. ``boston-seaport``) comes from
sample -> scene -> log.

The index is built lazily, on first use, by streaming the tables with ``ijson``: only the key-frame
rows of the channel and then their ego poses are kept, so ``v1.0-trainval`` (sample_data.json and
ego_pose.json of hundreds of MB) is read in one pass each with little memory. The index (a few MB) is
cached under ``<sdprior data dir>/cache/nuscenes-index/``, keyed by the tables' paths, sizes and
modification times; ``cache=False`` turns that off.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import DatasetError, OutputError, first_line
from .poseset import PoseSet
from .quaternion import quaternion_norms, yaw_deg_from_quaternion

#: Tables the pose index reads (``<dataroot>/<version>/<name>.json``).
TABLES = ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "scene", "log")
DEFAULT_CHANNEL = "LIDAR_TOP"

_INDEX_FORMAT = 2  # 2: scene tokens
_OK, _NO_KEY_FRAME, _NO_EGO_POSE = 0, 1, 2


#: tables larger than this show a progress bar while streamed (v1.0-trainval's sample_data, ego_pose)
_PROGRESS_MIN_BYTES = 50 * (1 << 20)


@dataclass
class _Index:
    """Samples in scene order with their pose (NaN unless status is _OK) and scene."""

    tokens: np.ndarray  # (N,) str
    poses: np.ndarray  # (N, 3) float64
    status: np.ndarray  # (N,) int8
    scene: np.ndarray  # (N,) int32, into scene_names
    scene_names: np.ndarray  # (S,) str
    scene_tokens: np.ndarray  # (S,) str
    scene_location: np.ndarray  # (S,) int32, into locations
    locations: np.ndarray  # (L,) str

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


class NuScenesPoses:
    """Poses and locations of the samples of one nuScenes version (see the module docstring).

    A :class:`~sdprior.poses.poseset.PoseSource` keyed by sample token. ``version=None`` picks the only
    version directory under ``dataroot`` (one holding sample.json).
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        channel: str = DEFAULT_CHANNEL,
        cache: bool = True,
    ) -> None:
        self.dataroot = Path(dataroot)
        if not self.dataroot.is_dir():
            raise DatasetError(f"nuScenes dataroot not found: {self.dataroot}")
        self.version = version or _detect_version(self.dataroot)
        self.table_dir = self.dataroot / self.version
        if not self.table_dir.is_dir():
            found = ", ".join(_versions(self.dataroot)) or "none"
            raise DatasetError(
                f"nuScenes version {self.version!r} not found under {self.dataroot} (versions there: {found})"
            )
        for name in TABLES:
            if not (self.table_dir / f"{name}.json").is_file():
                raise DatasetError(f"nuScenes table {name}.json is missing from {self.table_dir}")
        self.channel = channel
        self.cache = cache

    def __repr__(self) -> str:
        return f"NuScenesPoses({str(self.dataroot)!r}, {self.version!r})"

    # -- index -------------------------------------------------------------------------------------

    @cached_property
    def _index(self) -> _Index:
        cache_file = _cache_file(self.table_dir, self.channel) if self.cache else None
        if cache_file is not None:
            index = _load_cached(cache_file)
            if index is not None:
                return index
        index = _build_index(self.table_dir, self.channel)
        if cache_file is not None:
            _save_cached(cache_file, index)
        return index

    @cached_property
    def _row(self) -> dict[str, int]:
        return {token: i for i, token in enumerate(self._index.tokens.tolist())}

    # -- queries -----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._index.tokens)

    def __contains__(self, token: object) -> bool:
        return token in self._row

    def scene_names(self) -> list[str]:
        """Scene names in scene.json order."""
        return self._index.scene_names.tolist()

    def scene_tokens(self) -> list[str]:
        """Scene tokens in scene.json order (those of :meth:`scene_names`)."""
        return self._index.scene_tokens.tolist()

    def scenes_sample_tokens(self, scenes: Iterable[str]) -> list[str]:
        """The sample tokens of several scenes (by name), in scene order (scene.json order, then timestamp),
        whatever the order of ``scenes``; :class:`DatasetError` for a name not in this version."""
        index = self._index
        position = {name: i for i, name in enumerate(index.scene_names.tolist())}
        wanted = []
        for scene in scenes:
            if scene not in position:
                self.sample_tokens(scene)  # raises, naming the scenes there are
            wanted.append(position[scene])
        return index.tokens[np.isin(index.scene, np.asarray(wanted, dtype=np.int32))].tolist()

    def sample_tokens(self, scene: str | None = None) -> list[str]:
        """All sample tokens in scene order (scene.json order, then timestamp), or those of one scene (by name)."""
        index = self._index
        if scene is None:
            return index.tokens.tolist()
        names = index.scene_names.tolist()
        if scene not in names:
            shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
            raise DatasetError(f"unknown scene {scene!r} in {self.version} ({len(names)} scenes: {shown})")
        return index.tokens[index.scene == names.index(scene)].tolist()

    def _rows_of(self, tokens: Iterable[str]) -> np.ndarray:
        """Index rows of sample tokens; :class:`DatasetError` for an unknown token or one without a pose."""
        table = self._row
        rows = []
        for token in tokens:
            row = table.get(token)
            if row is None:
                raise DatasetError(self._unknown_token_message(token))
            rows.append(row)
        rows_array = np.asarray(rows, dtype=np.int64)
        status = self._index.status[rows_array]
        bad = np.flatnonzero(status != _OK)
        if bad.size:
            token = self._index.tokens[rows_array[bad[0]]]
            if status[bad[0]] == _NO_KEY_FRAME:
                raise DatasetError(
                    f"sample {token} has no {self.channel} key frame in sample_data.json ({self.version})"
                )
            raise DatasetError(
                f"the {self.channel} ego pose of sample {token} is missing from ego_pose.json ({self.version})"
            )
        return rows_array

    def sample_ids(self) -> list[str]:
        """Every sample token, in scene order (the :class:`~sdprior.poses.poseset.PoseSource` name of
        :meth:`sample_tokens`)."""
        return self.sample_tokens()

    def poses_at(self, tokens: Sequence[str]) -> np.ndarray:
        """Poses (N, 3) float64 (x, y metres, yaw degrees) of samples, in the given order."""
        return self._index.poses[self._rows_of(tokens)].copy()

    def pose_at(self, token: str) -> np.ndarray:
        """The pose (3,) of one sample."""
        return self.poses_at([token])[0]

    def pose(self, token: str) -> tuple[np.ndarray, str]:
        """(pose (3,) = x, y metres, yaw degrees, location) of one sample."""
        poses, locations = self.poses([token])
        return poses[0], locations[0]

    def poses(self, tokens: Sequence[str]) -> tuple[np.ndarray, list[str]]:
        """(poses (N, 3) float64, locations) of samples, in the given order."""
        rows = self._rows_of(tokens)
        index = self._index
        locations = index.locations[index.scene_location[index.scene[rows]]].tolist()
        return index.poses[rows].copy(), locations

    def location(self, token: str) -> str:
        """Location (map name) of a sample."""
        if token not in self._row:
            raise DatasetError(self._unknown_token_message(token))
        index = self._index
        return str(index.locations[index.scene_location[index.scene[self._row[token]]]])

    def pose_set(self, tokens: Sequence[str] | None = None) -> PoseSet:
        """A :class:`PoseSet` of the given samples (default: all, in scene order); ids are the tokens."""
        tokens = self.sample_tokens() if tokens is None else list(tokens)
        poses, locations = self.poses(tokens)
        return PoseSet(poses, list[str | None](locations), list(tokens))

    def _unknown_token_message(self, token: str) -> str:
        return (
            f"unknown sample token {token!r}: not among the {len(self)} samples of {self.version} in "
            f"{self.dataroot}{_token_hint(self._index.tokens, str(token))}"
        )


# -- building the index ------------------------------------------------------------------------------


def _versions(dataroot: Path) -> list[str]:
    return sorted(p.name for p in dataroot.iterdir() if p.is_dir() and (p / "sample.json").is_file())


def _detect_version(dataroot: Path) -> str:
    versions = _versions(dataroot)
    if len(versions) == 1:
        return versions[0]
    if not versions:
        raise DatasetError(f"no nuScenes tables under {dataroot} (expected {dataroot}/<version>/sample.json)")
    raise DatasetError(f"several nuScenes versions under {dataroot} ({', '.join(versions)}): choose one")


def _rows(table_dir: Path, name: str, fields: Sequence[str]) -> Iterator[tuple]:
    """Stream the rows of ``<name>.json`` (a JSON list of objects) as tuples of ``fields``."""
    import ijson
    from tqdm import tqdm

    path = table_dir / f"{name}.json"
    try:
        size = path.stat().st_size
        with (
            open(path, "rb") as raw,
            tqdm.wrapattr(
                raw,
                "read",
                total=size,
                desc=f"indexing {name}.json",
                unit="B",
                unit_scale=True,
                disable=None if size > _PROGRESS_MIN_BYTES else True,
            ) as fh,
        ):
            for i, row in enumerate(ijson.items(fh, "item", use_float=True)):
                try:
                    yield tuple(row[f] for f in fields)
                except (KeyError, TypeError):
                    missing = [f for f in fields if not isinstance(row, dict) or f not in row]
                    raise DatasetError(f"{path}: row {i} lacks field(s) {', '.join(missing)}") from None
    except ijson.JSONError as exc:
        raise DatasetError(
            f"{path} is not valid JSON: {first_line(exc) if str(exc).strip() else 'truncated'}"
        ) from None
    except OSError as exc:
        raise DatasetError(f"cannot read {path}: {exc.strerror or exc}") from None


def _build_index(table_dir: Path, channel: str) -> _Index:
    sensors = list(_rows(table_dir, "sensor", ("token", "channel")))
    channel_sensors = {token for token, ch in sensors if ch == channel}
    if not channel_sensors:
        channels = ", ".join(sorted({ch for _, ch in sensors})) or "none"
        raise DatasetError(f"{table_dir}/sensor.json has no {channel} sensor (channels: {channels})")
    calibrated = {
        tok
        for tok, sensor in _rows(table_dir, "calibrated_sensor", ("token", "sensor_token"))
        if sensor in channel_sensors
    }

    log_location = dict(_rows(table_dir, "log", ("token", "location")))
    scene_rows = list(_rows(table_dir, "scene", ("token", "name", "log_token")))
    scene_pos = {token: i for i, (token, _, _) in enumerate(scene_rows)}
    locations = sorted(set(log_location.values()))
    scene_location = []
    for _token, name, log_token in scene_rows:
        if log_token not in log_location:
            raise DatasetError(f"{table_dir}/scene.json: scene {name} refers to log {log_token}, which log.json lacks")
        scene_location.append(locations.index(log_location[log_token]))

    samples = []  # (scene position, timestamp, token)
    for token, scene_token, timestamp in _rows(table_dir, "sample", ("token", "scene_token", "timestamp")):
        if scene_token not in scene_pos:
            raise DatasetError(
                f"{table_dir}/sample.json: sample {token} refers to scene {scene_token}, which scene.json lacks"
            )
        samples.append((scene_pos[scene_token], timestamp, token))
    if not samples:
        raise DatasetError(f"{table_dir}/sample.json has no samples")
    samples.sort()

    # sample -> ego pose of its key frame; a later row wins, as in the devkit's sample['data'] index
    key_pose: dict[str, str] = {}
    fields = ("sample_token", "ego_pose_token", "calibrated_sensor_token", "is_key_frame")
    for sample_token, ego_token, calib_token, is_key in _rows(table_dir, "sample_data", fields):
        if is_key and calib_token in calibrated:
            key_pose[sample_token] = ego_token

    wanted = set(key_pose.values())
    ego_row: dict[str, int] = {}
    xy: list[list[float]] = []
    quats: list[list[float]] = []
    for token, translation, rotation in _rows(table_dir, "ego_pose", ("token", "translation", "rotation")):
        if token in wanted:
            ego_row[token] = len(xy)
            xy.append(translation[:2])
            quats.append(rotation)
    try:
        xy_arr = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        quat_arr = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    except (TypeError, ValueError):
        raise DatasetError(
            f"{table_dir}/ego_pose.json: translation must be [x, y, z] and rotation [w, x, y, z] numbers"
        ) from None
    ego_poses = np.column_stack([xy_arr, yaw_deg_from_quaternion(quat_arr)])
    bad = np.flatnonzero(~np.isfinite(ego_poses).all(axis=1) | (quaternion_norms(quat_arr) < 1e-6))
    if bad.size:
        token = next(t for t, r in ego_row.items() if r == bad[0])
        raise DatasetError(
            f"{table_dir}/ego_pose.json: ego pose {token} has a non-finite position or a zero quaternion"
        )

    n = len(samples)
    poses = np.full((n, 3), np.nan)
    status = np.full(n, _NO_KEY_FRAME, dtype=np.int8)
    for i, (_, _, token) in enumerate(samples):
        ego_token = key_pose.get(token)
        if ego_token is None:
            continue
        row = ego_row.get(ego_token)
        if row is None:
            status[i] = _NO_EGO_POSE
            continue
        poses[i] = ego_poses[row]
        status[i] = _OK
    return _Index(
        tokens=np.array([s[2] for s in samples], dtype=str),
        poses=poses,
        status=status,
        scene=np.array([s[0] for s in samples], dtype=np.int32),
        scene_names=np.array([name for _, name, _ in scene_rows], dtype=str).reshape(-1),
        scene_tokens=np.array([token for token, _, _ in scene_rows], dtype=str).reshape(-1),
        scene_location=np.array(scene_location, dtype=np.int32),
        locations=np.array(locations, dtype=str).reshape(-1),
    )


def _token_hint(tokens: np.ndarray, token: str) -> str:
    """'; did you mean ...' for a mistyped or truncated token, from the tokens sharing its longest prefix."""
    if not token:
        return ""
    ordered = np.sort(tokens)
    at = int(np.searchsorted(ordered, token))
    starting = ordered[at:][np.char.startswith(ordered[at:], token)] if at < len(ordered) else ordered[:0]
    if len(starting) == 1:
        return f"; did you mean {starting[0]}?"
    if len(starting) > 1:
        return f"; {len(starting)} tokens start with {token!r} (give more characters)"
    neighbours = ordered[max(at - 1, 0) : at + 1].tolist()
    best = max(neighbours, key=lambda t: _common_prefix_len(t, token), default="")
    if _common_prefix_len(best, token) >= 6:
        return f"; closest token: {best}"
    return ""


def _common_prefix_len(a: str, b: str) -> int:
    """Number of leading characters ``a`` and ``b`` share."""
    return next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))


# -- index cache -------------------------------------------------------------------------------------


def _cache_file(table_dir: Path, channel: str) -> Path | None:
    from ..settings import data_dir

    try:
        stats = []
        for name in TABLES:
            st = (table_dir / f"{name}.json").stat()
            stats.append([name, st.st_size, st.st_mtime_ns])
    except OSError:
        return None
    key = json.dumps([_INDEX_FORMAT, str(table_dir.resolve()), channel, stats])
    return data_dir() / "cache" / "nuscenes-index" / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.npz"


def _load_cached(path: Path) -> _Index | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return _Index(**{name: data[name] for name in _Index.__dataclass_fields__})
    except Exception:  # a damaged or outdated cache file is rebuilt, never an error
        return None


def _save_cached(path: Path, index: _Index) -> None:
    from ..atomicio import atomic_path

    try:
        with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **index.arrays())  # type: ignore[arg-type]  # numpy's stub types **kwds like allow_pickle
    except (OutputError, OSError):  # the cache only saves time: a read-only data dir is fine
        pass
