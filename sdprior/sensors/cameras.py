"""Cameras of a sample, torch-free: nuScenes and Argoverse 2 images with their calibration and ego poses.

A :class:`CameraFrame` is one image of one camera at the camera's own time. Frames (all metres,
right-handed): *camera* x right, y down, z forward (OpenCV's, as nuScenes and Argoverse 2 calibrate
them); *ego* x forward, y left, z up; *global* the dataset's map frame (nuScenes map / AV2 city: x east,
y north). Cameras fire at other times than the sample (nuScenes' six cameras within ~50 ms of the
LIDAR_TOP key frame; AV2's ring cameras at 20 Hz), and the ego moves in between, so each frame carries
two transforms:

- ``ego_from_camera``: the calibration, camera -> ego at the camera's time (nuScenes calibrated_sensor;
  AV2 ``calibration/egovehicle_SE3_sensor.feather``);
- ``sample_ego_from_camera_ego``: ego(sample time) <- global <- ego(camera time), from the two ego poses
  (nuScenes ego_pose rows; AV2 ``city_SE3_egovehicle.feather``);

and :attr:`CameraFrame.sample_ego_from_camera` is their product, camera -> the sample's ego frame, what a
projection onto the sample's ground plane needs. The sample's ego pose is that of its LiDAR: nuScenes'
key-frame LIDAR_TOP ego_pose (as :mod:`sdprior.poses.nuscenes` and HDMapNet), AV2's pose at the sweep's
timestamp. (HDMapNet's ``data/dataset.py`` and P-MapNet's ``data_osm/dataset.py`` ``get_imgs`` use the
calibration alone and ignore the ego motion between a camera and the sample, as if
``sample_ego_from_camera_ego`` were the identity; at 10 m/s and 40 ms that is 0.4 m.)

Pixels: ``intrinsic`` K (3x3 float64) maps camera points to pixel coordinates ``(u, v) = (K p)[:2] / z``
with integer coordinates at pixel centres (OpenCV's convention, nuScenes' and AV2's): column u in
[0, w-1], row v in [0, h-1]. AV2's distortion coefficients (k1..k3) are not applied, as av2-api's
``PinholeCamera.project_ego_to_img`` does not apply them.

Images: :mod:`sdprior.sensors.images` (decoding, resizing with the intrinsic adjusted); the ground-plane
projection of a sample's cameras: :mod:`sdprior.sensors.ground_projection`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ConfigError, DatasetError
from .feather_tables import read_feather_columns
from .paths import relative_to_root
from .se3 import se3_inverse

if TYPE_CHECKING:
    from .nuscenes_tables import NuScenesSensorTables

#: nuScenes' six cameras, in HDMapNet's / P-MapNet's order (``data/const.py`` CAMS)
NUSCENES_CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
#: Argoverse 2's seven ring cameras (av2-api's ``RingCameras`` order)
AV2_RING_CAMERAS = (
    "ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left", "ring_rear_right",
    "ring_side_left", "ring_side_right",
)  # fmt: skip
#: Argoverse 2's stereo pair (readable too; not among the default cameras)
AV2_STEREO_CAMERAS = ("stereo_front_left", "stereo_front_right")
#: the channel whose key-frame ego pose is a nuScenes sample's pose
NUSCENES_REFERENCE_CHANNEL = "LIDAR_TOP"

AV2_CAMERA_DIR = Path("sensors") / "cameras"
AV2_INTRINSICS_FILE = Path("calibration") / "intrinsics.feather"
AV2_EXTRINSICS_FILE = Path("calibration") / "egovehicle_SE3_sensor.feather"
#: image file names an AV2 camera folder may hold (``<timestamp_ns>.jpg``; ``.png`` for rendered logs)
AV2_IMAGE_SUFFIXES = (".jpg", ".png")
#: an AV2 camera's image is the nearest to the sample's timestamp, if it is at most this far (ns):
#: half a 10 Hz LiDAR period (ring cameras run at 20 Hz, so the nearest is normally <= 25 ms away)
AV2_MAX_IMAGE_GAP_NS = 50_000_000


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera's image of a sample, with its calibration and ego motion (see the module docstring).

    ``name``: the camera (``CAM_FRONT``, ``ring_front_center``); ``path``: the image file; ``file``: the
    same relative to the dataset root (POSIX); ``intrinsic`` (3, 3) float64 pixels; ``ego_from_camera``
    (4, 4) float64; ``sample_ego_from_camera_ego`` (4, 4) float64; ``size`` (width, height) pixels of the
    image at its original size; ``timestamp_ns`` the image's time and ``sample_timestamp_ns`` the
    sample's (nanoseconds; nuScenes' microseconds x 1000).
    """

    name: str
    path: Path
    file: str
    intrinsic: np.ndarray
    ego_from_camera: np.ndarray
    sample_ego_from_camera_ego: np.ndarray
    size: tuple[int, int]
    timestamp_ns: int
    sample_timestamp_ns: int

    def __post_init__(self) -> None:
        k = np.asarray(self.intrinsic, dtype=np.float64)
        ext = np.asarray(self.ego_from_camera, dtype=np.float64)
        motion = np.asarray(self.sample_ego_from_camera_ego, dtype=np.float64)
        if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise DatasetError(
                f"camera {self.name}: intrinsic must be 3x3 with positive focal lengths, got {k.tolist()}"
            )
        for what, mat in (("ego_from_camera", ext), ("sample_ego_from_camera_ego", motion)):
            if mat.shape != (4, 4) or not np.isfinite(mat).all():
                raise DatasetError(f"camera {self.name}: {what} must be a finite 4x4 transform")
        width, height = (int(v) for v in self.size)
        if width < 1 or height < 1:
            raise DatasetError(f"camera {self.name}: image size must be positive, got {self.size}")
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "intrinsic", k)
        object.__setattr__(self, "ego_from_camera", ext)
        object.__setattr__(self, "sample_ego_from_camera_ego", motion)
        object.__setattr__(self, "size", (width, height))
        object.__setattr__(self, "timestamp_ns", int(self.timestamp_ns))
        object.__setattr__(self, "sample_timestamp_ns", int(self.sample_timestamp_ns))

    @property
    def sample_ego_from_camera(self) -> np.ndarray:
        """(4, 4) camera -> the sample's ego frame (ego motion included)."""
        return self.sample_ego_from_camera_ego @ self.ego_from_camera

    @property
    def camera_from_sample_ego(self) -> np.ndarray:
        """(4, 4) the sample's ego frame -> camera (the inverse of :attr:`sample_ego_from_camera`)."""
        return se3_inverse(self.sample_ego_from_camera)

    @property
    def dt(self) -> float:
        """t_camera - t_sample, seconds (negative: the camera fired before the sample)."""
        return (self.timestamp_ns - self.sample_timestamp_ns) * 1e-9

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]


def camera_names(cameras: str | Iterable[str] | None, known: Sequence[str], default: Sequence[str]) -> tuple[str, ...]:
    """The cameras asked for: ``None`` (or ``"all"``) -> ``default``; a comma-separated string or names.

    :class:`ConfigError` ``cameras: ...`` for an unknown or repeated name, or an empty list.
    """
    if cameras is None or cameras == "all":
        return tuple(default)
    names = [c.strip() for c in cameras.split(",")] if isinstance(cameras, str) else [str(c).strip() for c in cameras]
    names = [n for n in names if n]
    if not names:
        raise ConfigError(f"cameras: give at least one camera name (known: {', '.join(known)})")
    unknown = [n for n in names if n not in known]
    if unknown:
        import difflib

        close = difflib.get_close_matches(unknown[0], known, n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ConfigError(f"cameras: unknown camera {unknown[0]!r} (known: {', '.join(known)}){hint}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(f"cameras: {repeated[0]} is named twice")
    return tuple(names)


def missing_images(frames: Iterable[CameraFrame]) -> list[Path]:
    """The frames' image files that are not there."""
    return [f.path for f in frames if not f.path.is_file()]


def check_images_exist(frames: Sequence[CameraFrame]) -> None:
    """:class:`DatasetError` naming the first missing image file (and how many are missing)."""
    missing = missing_images(frames)
    if missing:
        more = f" (and {len(missing) - 1} more of the {len(frames)} images)" if len(missing) > 1 else ""
        raise DatasetError(f"camera image not found: {missing[0]}{more}")


# -- nuScenes ----------------------------------------------------------------------------------------


def nuscenes_tables(
    dataroot: str | Path, version: str | None, cameras: Sequence[str] = NUSCENES_CAMERAS
) -> NuScenesSensorTables:
    """The sensor tables a camera reader needs: LIDAR_TOP (the sample's pose) and the cameras."""
    from .nuscenes_tables import NuScenesSensorTables

    return NuScenesSensorTables(dataroot, version, channels=(NUSCENES_REFERENCE_CHANNEL, *cameras))


def nuscenes_camera_frames(
    tables: NuScenesSensorTables, sample_token: str, cameras: str | Iterable[str] | None = None
) -> list[CameraFrame]:
    """The :class:`CameraFrame` of each camera of a nuScenes sample (``tables`` from :func:`nuscenes_tables`
    with these cameras among its channels); image files are not opened."""
    names = camera_names(cameras, NUSCENES_CAMERAS, NUSCENES_CAMERAS)
    absent = [n for n in names if n not in tables.channels]
    if absent:
        raise ConfigError(f"cameras: {absent[0]} is not among the tables' channels ({', '.join(tables.channels)})")
    ref = tables.key_frame(sample_token, NUSCENES_REFERENCE_CHANNEL)
    ego_ref_from_global = se3_inverse(ref.global_from_ego)
    root = tables.dataroot
    frames = []
    for name in names:
        row = tables.key_frame(sample_token, name)
        if not row.camera_intrinsic.any():
            raise DatasetError(f"camera {name} of sample {sample_token} has no calibration (camera_intrinsic)")
        size = (row.width, row.height)
        if min(size) < 1:
            raise DatasetError(
                f"sample_data {row.token} ({name}) has no image size (width {row.width}, height {row.height})"
            )
        frames.append(
            CameraFrame(
                name=name,
                path=root / row.filename,
                file=row.filename,
                intrinsic=row.camera_intrinsic.copy(),
                ego_from_camera=row.ego_from_sensor.copy(),
                sample_ego_from_camera_ego=ego_ref_from_global @ row.global_from_ego,
                size=size,
                timestamp_ns=row.timestamp * 1000,
                sample_timestamp_ns=ref.timestamp * 1000,
            )
        )
    return frames


def nuscenes_cameras(
    dataroot: str | Path, version: str | None, sample_token: str, cameras: str | Iterable[str] | None = None
) -> list[CameraFrame]:
    """The camera frames of one nuScenes sample: each ``CAM_*`` key-frame sample_data with its own
    ego_pose and calibrated_sensor (``cameras``: names or ``"CAM_FRONT,CAM_BACK"``; default the six, in
    :data:`NUSCENES_CAMERAS` order). ``version=None`` picks the only version. Reads the tables each call:
    for many samples, build :func:`nuscenes_tables` once and call :func:`nuscenes_camera_frames`."""
    names = camera_names(cameras, NUSCENES_CAMERAS, NUSCENES_CAMERAS)
    return nuscenes_camera_frames(nuscenes_tables(dataroot, version, names), str(sample_token).strip(), names)


# -- Argoverse 2 -------------------------------------------------------------------------------------


class AV2CameraRig:
    """An Argoverse 2 log's cameras: calibration (intrinsics, extrinsics), ego poses and image listings,
    read once (for many samples of the log). See :func:`av2_cameras`."""

    def __init__(self, log_dir: str | Path, root: str | Path | None = None) -> None:
        self.log_dir = Path(log_dir)
        if not self.log_dir.is_dir():
            raise DatasetError(f"Argoverse 2 log directory not found: {self.log_dir}")
        self.root = Path(root) if root is not None else self.log_dir
        self._stamps: dict[str, np.ndarray] = {}

    @cached_property
    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        from .lidar import av2_city_from_ego

        return av2_city_from_ego(self.log_dir)

    @cached_property
    def intrinsics(self) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
        """Camera name -> (K 3x3, (width, height)) from ``calibration/intrinsics.feather``."""
        path = self.log_dir / AV2_INTRINSICS_FILE
        columns = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px")
        table = read_feather_columns(path, columns, "Argoverse 2 camera intrinsics")
        col = {c: table.column(c).to_pylist() for c in columns}
        out = {}
        for i, name in enumerate(col["sensor_name"]):
            fx, fy, cx, cy = (float(col[c][i]) for c in ("fx_px", "fy_px", "cx_px", "cy_px"))
            out[str(name)] = (
                np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                (int(col["width_px"][i]), int(col["height_px"][i])),
            )
        return out

    @cached_property
    def extrinsics(self) -> dict[str, np.ndarray]:
        """Sensor name -> ego_from_sensor 4x4 from ``calibration/egovehicle_SE3_sensor.feather``."""
        from .lidar import _read_se3_table

        names, transforms = _read_se3_table(
            self.log_dir / AV2_EXTRINSICS_FILE, "sensor_name", "Argoverse 2 calibration"
        )
        return {str(n): t for n, t in zip(names.tolist(), transforms, strict=True)}

    def image_stamps(self, camera: str) -> np.ndarray:
        """Sorted int64 timestamps (ns) of ``sensors/cameras/<camera>/<timestamp_ns>.jpg`` (or .png)."""
        if camera not in self._stamps:
            folder = self.log_dir / AV2_CAMERA_DIR / camera
            stamps = sorted(
                int(p.stem) for p in folder.glob("*") if p.suffix in AV2_IMAGE_SUFFIXES and p.stem.isdigit()
            )
            self._stamps[camera] = np.asarray(stamps, dtype=np.int64)
        return self._stamps[camera]

    def _image_path(self, camera: str, stamp: int) -> Path:
        folder = self.log_dir / AV2_CAMERA_DIR / camera
        for suffix in AV2_IMAGE_SUFFIXES:
            path = folder / f"{stamp}{suffix}"
            if path.is_file():
                return path
        return folder / f"{stamp}.jpg"

    def _pose(self, stamp: int, what: str) -> np.ndarray:
        stamps, city_from_ego = self.poses
        row = int(np.searchsorted(stamps, stamp))
        if row >= len(stamps) or stamps[row] != stamp:
            raise DatasetError(
                f"log {self.log_dir.name}: city_SE3_egovehicle.feather has no ego pose at {what} timestamp {stamp}"
            )
        return city_from_ego[row]

    def frames(
        self, timestamp_ns: int, cameras: str | Iterable[str] | None = None, max_gap_ns: int = AV2_MAX_IMAGE_GAP_NS
    ) -> list[CameraFrame]:
        """The :class:`CameraFrame` per camera for the sample at ``timestamp_ns`` (see :func:`av2_cameras`)."""
        if isinstance(timestamp_ns, bool) or not isinstance(timestamp_ns, (int, np.integer)):
            raise ConfigError(f"timestamp_ns must be an integer number of nanoseconds, not {timestamp_ns!r}")
        names = camera_names(cameras, AV2_RING_CAMERAS + AV2_STEREO_CAMERAS, AV2_RING_CAMERAS)
        ego_ref_from_city = se3_inverse(self._pose(int(timestamp_ns), "the sample's"))
        frames = []
        for name in names:
            stamps = self.image_stamps(name)
            if not len(stamps):
                raise DatasetError(
                    f"log {self.log_dir.name} has no {name} image: {self.log_dir / AV2_CAMERA_DIR / name} holds no "
                    "<timestamp_ns>.jpg"
                )
            stamp = int(stamps[np.argmin(np.abs(stamps - np.int64(timestamp_ns)))])
            if abs(stamp - int(timestamp_ns)) > max_gap_ns:
                raise DatasetError(
                    f"log {self.log_dir.name}: the {name} image nearest to {timestamp_ns} is "
                    f"{(stamp - int(timestamp_ns)) / 1e6:+.1f} ms away (more than {max_gap_ns / 1e6:g} ms)"
                )
            if name not in self.intrinsics:
                raise DatasetError(f"camera {name} has no calibration in {self.log_dir / AV2_INTRINSICS_FILE}")
            if name not in self.extrinsics:
                raise DatasetError(f"camera {name} has no calibration in {self.log_dir / AV2_EXTRINSICS_FILE}")
            k, size = self.intrinsics[name]
            path = self._image_path(name, stamp)
            frames.append(
                CameraFrame(
                    name=name,
                    path=path,
                    file=relative_to_root(path, self.root, "camera image"),
                    intrinsic=k.copy(),
                    ego_from_camera=self.extrinsics[name].copy(),
                    sample_ego_from_camera_ego=ego_ref_from_city @ self._pose(stamp, f"the {name} image's"),
                    size=size,
                    timestamp_ns=stamp,
                    sample_timestamp_ns=int(timestamp_ns),
                )
            )
        return frames


def av2_cameras(
    log_dir: str | Path,
    timestamp_ns: int,
    cameras: str | Iterable[str] | None = None,
    max_gap_ns: int = AV2_MAX_IMAGE_GAP_NS,
) -> list[CameraFrame]:
    """The camera frames of an Argoverse 2 sample (the ego pose at ``timestamp_ns``, e.g. a LiDAR sweep's):
    per camera (default the seven ring cameras, :data:`AV2_RING_CAMERAS`) the image
    ``sensors/cameras/<camera>/<t>.jpg`` nearest to ``timestamp_ns`` (at most ``max_gap_ns`` away), its
    intrinsics and extrinsics from ``calibration/``, and the ego pose at ``t`` from
    ``city_SE3_egovehicle.feather`` (which must hold poses at both timestamps, as AV2 logs do).
    ``file`` is relative to ``log_dir``."""
    return AV2CameraRig(log_dir).frames(timestamp_ns, cameras, max_gap_ns)
