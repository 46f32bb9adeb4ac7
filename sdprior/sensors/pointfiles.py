"""Raw LiDAR sweep files, read as documented (no devkit): nuScenes ``.pcd.bin`` and Argoverse 2 ``.feather``.

- nuScenes ``LIDAR_TOP`` ``*.pcd.bin``: a flat little-endian float32 array of (x, y, z, intensity, ring
  index) rows in the sensor frame (metres; intensity 0..255 as a float). The ring index is dropped, as
  the devkit's ``LidarPointCloud.from_file`` drops it.
- Argoverse 2 ``sensors/lidar/<timestamp_ns>.feather``: columns x, y, z (float16, metres, ego frame at the
  sweep's timestamp, motion-compensated), intensity (uint8 0..255), laser_number (uint8 0..63: the two
  stacked 32-beam lidars), offset_ns (int32). x, y, z, intensity are read and cast to float32.

Both readers return ``(N, 4)`` float32 ``x, y, z, intensity`` in the file's own frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError, InputFileError, first_line

#: bytes per nuScenes point: 5 float32
PCD_BIN_ROW_BYTES = 20
#: the Argoverse 2 sweep columns read (laser_number and offset_ns are not needed)
AV2_COLUMNS = ("x", "y", "z", "intensity")
AV2_ALL_COLUMNS = ("x", "y", "z", "intensity", "laser_number", "offset_ns")


def _missing(path: Path, what: str) -> DatasetError:
    return DatasetError(f"{what} not found: {path}")


def read_pcd_bin(path: str | Path) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` sweep as (N, 4) float32 x, y, z, intensity (sensor frame, metres; 0..255).

    :class:`InputFileError` if its size is not a multiple of 20 bytes (5 float32 per point).
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype="<f4")
    except FileNotFoundError:
        raise _missing(path, "LiDAR sweep file") from None
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if raw.size % 5:
        raise InputFileError(
            f"{path} is not a nuScenes .pcd.bin point file: its size ({raw.size * 4} bytes) is not a "
            f"multiple of {PCD_BIN_ROW_BYTES} (5 float32 per point: x, y, z, intensity, ring)"
        )
    return np.ascontiguousarray(raw.reshape(-1, 5)[:, :4], dtype=np.float32)


def read_av2_feather(path: str | Path) -> np.ndarray:
    """An Argoverse 2 lidar sweep as (N, 4) float32 x, y, z, intensity (ego frame at the sweep time,
    metres; intensity 0..255). :class:`InputFileError` for a file that is not feather or lacks a column."""
    import pyarrow as pa
    import pyarrow.feather as feather

    path = Path(path)
    try:
        table = feather.read_table(path, memory_map=True)
    except FileNotFoundError:
        raise _missing(path, "LiDAR sweep file") from None
    except (pa.ArrowException, OSError) as exc:
        raise InputFileError(f"{path} is not a readable feather file: {first_line(exc)}") from None
    missing = [c for c in AV2_COLUMNS if c not in table.column_names]
    if missing:
        raise InputFileError(
            f"{path} is not an Argoverse 2 lidar sweep: it lacks column(s) {', '.join(missing)} "
            f"(expected {', '.join(AV2_ALL_COLUMNS)})"
        )
    out = np.empty((table.num_rows, 4), dtype=np.float32)
    for k, name in enumerate(AV2_COLUMNS):
        column = table.column(name)
        if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
            raise InputFileError(f"{path}: column {name} is {column.type}, not a number")
        out[:, k] = column.to_numpy()  # float16 / uint8 -> float32 exactly
    return out


def read_sweep_file(path: str | Path, file_format: str) -> np.ndarray:
    """(N, 4) float32 of a sweep file of ``file_format`` ``"nuscenes"`` or ``"av2"``."""
    if file_format == "nuscenes":
        return read_pcd_bin(path)
    if file_format == "av2":
        return read_av2_feather(path)
    raise InputFileError(f"unknown LiDAR file format {file_format!r} (known: nuscenes, av2)")
