"""Pose files: CSV with a header ``x,y,yaw_deg`` (optional ``city``, ``sample_id``) or ``.npy`` (N, 3).

Poses are city-frame x east, y north (metres) and yaw (degrees counter-clockwise from east). In a CSV,
other columns are ignored, an empty ``city`` cell means "unknown", and ``sample_id`` values must be
unique (rows without the column are named ``pose0``, ``pose1``, ...). Errors name the file line (CSV,
the header is line 1) or the row (``.npy``, counted from 0).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ..errors import InputFileError, PoseError, first_line
from .check import as_poses, yaw_error
from .poseset import PoseSet, default_sample_ids

POSE_COLUMNS = ("x", "y", "yaw_deg")
OPTIONAL_COLUMNS = ("city", "sample_id")


def read_pose_file(path: str | Path) -> PoseSet:
    """Read a ``.csv`` or ``.npy`` pose file into a :class:`PoseSet` (float64 poses, city frame)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"pose file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return read_pose_csv(path)
    if suffix == ".npy":
        return read_pose_npy(path)
    raise PoseError(
        f"pose file {path.name}: unknown type {suffix or '(no extension)'!r}; use .csv (x,y,yaw_deg) or .npy (N x 3)"
    )


def read_pose_csv(path: str | Path) -> PoseSet:
    """Read a CSV pose file (see the module docstring)."""
    path = Path(path)
    name = path.name
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise PoseError(f"{name}: empty file; expected a header x,y,yaw_deg[,city][,sample_id]")
            columns = [h.strip().lower() for h in header]
            missing = [c for c in POSE_COLUMNS if c not in columns]
            if missing:
                raise PoseError(
                    f"{name}: missing column(s) {', '.join(missing)} (header: {','.join(columns)}); "
                    "expected x,y,yaw_deg[,city][,sample_id]"
                )
            at = {c: columns.index(c) for c in (*POSE_COLUMNS, *OPTIONAL_COLUMNS) if c in columns}
            rows: list[list[float]] = []
            cities: list[str | None] = []
            ids: list[str] = []
            id_lines: dict[str, int] = {}
            for record in reader:
                line = reader.line_num
                if not any(cell.strip() for cell in record):
                    continue
                rows.append([_number(record, at[c], c, name, line) for c in POSE_COLUMNS])
                if "city" in at:
                    city = _cell(record, at["city"])
                    cities.append(city or None)
                if "sample_id" in at:
                    sample_id = _cell(record, at["sample_id"])
                    if not sample_id:
                        raise PoseError(f"{name} line {line}: empty sample_id")
                    if sample_id in id_lines:
                        raise PoseError(
                            f"{name} line {line}: duplicate sample_id {sample_id!r} (first on line {id_lines[sample_id]})"
                        )
                    id_lines[sample_id] = line
                    ids.append(sample_id)
    except UnicodeDecodeError:
        raise PoseError(f"{name}: not a UTF-8 text file") from None
    except csv.Error as exc:
        raise PoseError(f"{name}: unreadable CSV: {exc}") from None
    if not rows:
        raise PoseError(f"{name}: no poses (only a header)")
    return PoseSet(np.array(rows, dtype=np.float64), cities or [None] * len(rows), ids or default_sample_ids(len(rows)))


def _cell(record: list[str], index: int) -> str:
    return record[index].strip() if index < len(record) else ""


def _number(record: list[str], index: int, column: str, name: str, line: int) -> float:
    text = _cell(record, index)
    if not text:
        raise PoseError(f"{name} line {line}: missing value for {column}")
    try:
        value = float(text)
    except ValueError:
        raise PoseError(f"{name} line {line}: {column} is not a number ({text!r})") from None
    if not math.isfinite(value):
        raise PoseError(f"{name} line {line}: {column} is not finite ({text!r})")
    problem = yaw_error(value) if column == "yaw_deg" else None
    if problem:
        raise PoseError(f"{name} line {line}: {problem}")
    return value


def read_pose_npy(path: str | Path) -> PoseSet:
    """Read an ``.npy`` array of shape (N, 3): x, y (metres), yaw (degrees); no cities, ids ``pose<i>``."""
    path = Path(path)
    name = path.name
    try:
        array = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise PoseError(f"{name}: not a numeric .npy array ({first_line(exc)})") from None
    except (OSError, EOFError) as exc:
        raise PoseError(f"{name}: unreadable .npy file ({exc or 'truncated'})") from None
    if not isinstance(array, np.ndarray):
        raise PoseError(f"{name}: expected a single array (.npy), not an archive")
    if array.ndim != 2 or array.shape[1] != 3 or array.shape[0] == 0:
        raise PoseError(
            f"{name}: expected shape (N, 3) with N >= 1 (x, y in metres, yaw in degrees); got {array.shape}"
        )
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise PoseError(f"{name}: expected a float or integer array; got dtype {array.dtype}")
    poses = as_poses(array, name)
    return PoseSet(poses, [None] * len(poses), default_sample_ids(len(poses)))
