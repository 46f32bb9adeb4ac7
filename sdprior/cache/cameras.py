"""Cameras in a training cache: ``cameras.parquet``, one row per camera image of every sample, so training
reads (and decodes, in its workers) the raw images of the dataset root the cache records.

Why records and not pixels: six nuScenes images are ~1.5 MB of JPEG a sample (8 MB decoded), so copying
them would double the dataset; a record is a file name and two small matrices per image.

Columns: ``sample`` (int64, the cache's sample index), ``camera`` (string, e.g. ``CAM_FRONT``), ``file``
(string, relative to the root), ``intrinsic`` (9 float64, row-major 3x3, pixels of the original image),
``ego_from_camera`` (16 float64: the calibration, camera -> ego at the camera's time),
``sample_ego_from_camera`` (16 float64: camera -> the sample's ego frame, ego motion included),
``width`` / ``height`` (int32 pixels), ``timestamp_ns`` / ``sample_timestamp_ns`` (int64). The schema
metadata ``sdprior_cameras`` (JSON) holds ``root`` (absolute dataset root), ``format`` (``nuscenes`` /
``av2``), ``cameras`` (the names, in order), ``samples`` and ``samples_sha256`` (the manifest's, tying the
file to its cache). Frames and conventions: :mod:`sdprior.sensors.cameras`. pyarrow is imported inside
the functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..sensors.cameras import CameraFrame
from .layout import CAMERAS_NAME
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

CAMERAS_FORMAT_VERSION = 1
CAMERAS_TABLE = SideTable(
    CAMERAS_NAME, b"sdprior_cameras", CAMERAS_FORMAT_VERSION, "camera", "cameras", "rebuild with --cameras"
)


@dataclass
class CacheCameras:
    """Every sample's camera frames and where the images are (``root``)."""

    root: Path
    format: str
    cameras: tuple[str, ...]
    frames: list[list[CameraFrame]]


def camera_records(
    selected: CacheSamples, cameras: str | Sequence[str] | None = None, progress: bool | None = None
) -> CacheCameras:
    """The camera frames of every selected sample (nuScenes ``--dataroot`` or Argoverse 2 ``--av2-root``
    samples; ``cameras`` default all: nuScenes' six, AV2's seven ring cameras), every image checked to
    exist. :class:`ConfigError` for samples of another source or an unknown camera,
    :class:`DatasetError` for a missing image or calibration."""
    from tqdm import tqdm

    from ..sensors import cameras as cams

    selection = selected.selection or {}
    source = selection.get("source")
    ids = selected.samples.sample_ids
    bar = {"desc": "camera records", "unit": " samples", "disable": None if progress is None else not progress}
    frames: list[list[CameraFrame]] = []
    if source == "nuscenes":
        names = cams.camera_names(cameras, cams.NUSCENES_CAMERAS, cams.NUSCENES_CAMERAS)
        tables = cams.nuscenes_tables(selection["dataroot"], selection.get("version"), names)
        root = tables.dataroot.resolve()
        frames = [cams.nuscenes_camera_frames(tables, token, names) for token in tqdm(ids, **bar)]
        file_format = "nuscenes"
    elif source == "av2":
        from ..poses.av2 import find_av2_log_dirs

        names = cams.camera_names(cameras, cams.AV2_RING_CAMERAS + cams.AV2_STEREO_CAMERAS, cams.AV2_RING_CAMERAS)
        root = Path(selection["root"]).resolve()
        logs = {d.name: d for d in find_av2_log_dirs(root)}
        rigs: dict[str, cams.AV2CameraRig] = {}
        for sample_id in tqdm(ids, **bar):
            log_id, stamp = av2_sample(sample_id, logs, root)
            if log_id not in rigs:
                rigs[log_id] = cams.AV2CameraRig(logs[log_id], root=root)
            frames.append(rigs[log_id].frames(stamp, names))
        file_format = "av2"
    else:
        raise no_sensor_data("cameras need samples of a dataset with images", source)
    records = CacheCameras(root, file_format, tuple(names), frames)
    missing = missing_images(records)
    if missing:
        raise missing_files_error("camera image", "images", missing)
    return records


def missing_images(records: CacheCameras, root: Path | None = None) -> list[Path]:
    """Image files of the records that are not under ``root`` (default: the recorded root)."""
    base = records.root if root is None else root
    return missing_files(base, (f.file for sample in records.frames for f in sample))


def write_cameras(out: str | Path, records: CacheCameras, samples_sha256: str) -> Path:
    """Write ``<out>/cameras.parquet`` atomically (replacing an older one) and return its path."""
    import pyarrow as pa

    rows = [(i, f) for i, sample in enumerate(records.frames) for f in sample]
    table = pa.table(
        {
            "sample": pa.array([i for i, _ in rows], pa.int64()),
            "camera": pa.array([f.name for _, f in rows], pa.string()),
            "file": pa.array([f.file for _, f in rows], pa.string()),
            "intrinsic": fixed_matrices([f.intrinsic for _, f in rows], 9),
            "ego_from_camera": fixed_matrices([f.ego_from_camera for _, f in rows], 16),
            "sample_ego_from_camera": fixed_matrices([f.sample_ego_from_camera for _, f in rows], 16),
            "width": pa.array([f.width for _, f in rows], pa.int32()),
            "height": pa.array([f.height for _, f in rows], pa.int32()),
            "timestamp_ns": pa.array([f.timestamp_ns for _, f in rows], pa.int64()),
            "sample_timestamp_ns": pa.array([f.sample_timestamp_ns for _, f in rows], pa.int64()),
        }
    )
    meta = {
        "root": str(records.root),
        "format": records.format,
        "cameras": list(records.cameras),
        "samples": len(records.frames),
        "samples_sha256": samples_sha256,
    }
    return CAMERAS_TABLE.write(out, table, meta)


class CameraIndex:
    """A cache's ``cameras.parquet`` read back: :meth:`frames` of sample i (O(1)), the recorded ``root``."""

    def __init__(self, path: str | Path, n_samples: int | None = None, samples_sha256: str | None = None) -> None:
        self.path = Path(path)
        with CAMERAS_TABLE.reading(self.path):
            table, meta = CAMERAS_TABLE.load(self.path)
            sample = table.column("sample").to_numpy()
            self.names: list[str] = table.column("camera").to_pylist()
            self.files: list[str] = table.column("file").to_pylist()
            self.intrinsics = square_matrices(table.column("intrinsic"), 3)
            self.ego_from_camera = square_matrices(table.column("ego_from_camera"), 4)
            self.sample_ego_from_camera = square_matrices(table.column("sample_ego_from_camera"), 4)
            self.sizes = np.stack([table.column(c).to_numpy() for c in ("width", "height")], axis=1).astype(np.int64)
            self.stamps = np.stack(
                [table.column(c).to_numpy() for c in ("timestamp_ns", "sample_timestamp_ns")], axis=1
            ).astype(np.int64)
        CAMERAS_TABLE.check_version(self.path, meta)
        self.meta = meta
        self.root = Path(meta["root"])
        self.format: str = meta["format"]
        self.cameras: tuple[str, ...] = tuple(meta["cameras"])
        self.starts = CAMERAS_TABLE.sample_starts(self.path, meta, sample, n_samples, samples_sha256, row="image")

    def __len__(self) -> int:
        return len(self.starts) - 1

    def frames(self, i: int, root: Path | None = None) -> list[CameraFrame]:
        """Sample i's :class:`CameraFrame` list (images under ``root``, default the recorded root)."""
        base = self.root if root is None else root
        lo, hi = int(self.starts[i]), int(self.starts[i + 1])
        return [
            CameraFrame(
                name=self.names[k],
                path=base / self.files[k],
                file=self.files[k],
                intrinsic=self.intrinsics[k],
                ego_from_camera=self.ego_from_camera[k],
                # the record holds the product; recover the ego motion so the frame says the same
                sample_ego_from_camera_ego=self.sample_ego_from_camera[k] @ _inverse(self.ego_from_camera[k]),
                size=(int(self.sizes[k, 0]), int(self.sizes[k, 1])),
                timestamp_ns=int(self.stamps[k, 0]),
                sample_timestamp_ns=int(self.stamps[k, 1]),
            )
            for k in range(lo, hi)
        ]

    def all_files(self) -> list[str]:
        """Every distinct image file, sorted."""
        return sorted(set(self.files))


def _inverse(transform: np.ndarray) -> np.ndarray:
    from ..sensors.se3 import se3_inverse

    return se3_inverse(transform)


def read_sample_cameras(frames: Sequence[CameraFrame], size: tuple[int, int] | None = None) -> dict[str, Any]:
    """What ``CacheDataset.read_cameras`` returns for one sample's frames (see there)."""
    from ..sensors.images import read_images, read_resized

    if size is None:
        images = read_images(frames)
        intrinsics = [f.intrinsic for f in frames]
    else:
        pairs = [read_resized(f, size) for f in frames]
        images, intrinsics = [im for im, _ in pairs], [k for _, k in pairs]
    same = len({im.shape for im in images}) == 1
    return {
        "images": np.stack(images) if same else images,
        "intrinsics": np.stack(intrinsics),
        "sample_ego_from_camera": np.stack([f.sample_ego_from_camera for f in frames]),
        "ego_from_camera": np.stack([f.ego_from_camera for f in frames]),
        "names": [f.name for f in frames],
        "sizes": np.array([(im.shape[1], im.shape[0]) for im in images], dtype=np.int64),
    }


def cameras_problem(root: Path, n_samples: int, samples_sha256: str | None = None) -> str | None:
    """Why a cache's ``cameras.parquet`` is unreadable or names images that are gone, or ``None`` (also
    ``None`` for a cache without cameras)."""
    return CAMERAS_TABLE.problem(root, lambda path: CameraIndex(path, n_samples, samples_sha256), "images")


def describe(records: CacheCameras) -> str:
    """'N images (k cameras) of M samples' for messages."""
    n = sum(len(s) for s in records.frames)
    return f"{n} images ({len(records.cameras)} cameras) of {len(records.frames)} samples"
