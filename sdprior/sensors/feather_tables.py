"""Argoverse 2 calibration and pose tables (feather files) read with one-line errors."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import DatasetError, InputFileError, first_line


def read_feather_columns(path: Path, columns: Sequence[str], what: str) -> Any:
    """The pyarrow table of the feather file ``path``, checked to have ``columns``; ``what`` names the
    table in messages (e.g. "Argoverse 2 camera intrinsics"). :class:`DatasetError` for a missing file,
    :class:`InputFileError` for an unreadable one or a missing column."""
    import pyarrow as pa
    import pyarrow.feather as feather

    try:
        table = feather.read_table(path)
    except FileNotFoundError:
        raise DatasetError(f"{what} not found: {path}") from None
    except (pa.ArrowException, OSError) as exc:
        raise InputFileError(f"{path} is not a readable feather file: {first_line(exc)}") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise InputFileError(f"{path} lacks column(s) {', '.join(missing)} ({what})")
    return table
