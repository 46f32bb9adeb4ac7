"""Sensor files named relative to their dataset root, as caches and recipes record them."""

from __future__ import annotations

from pathlib import Path

from ..errors import DatasetError


def relative_to_root(path: Path, root: Path, what: str) -> str:
    """``path`` relative to ``root`` (both resolved), POSIX separators; :class:`DatasetError` naming the
    file as ``what`` (e.g. "sweep file") when it is not under the root."""
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        raise DatasetError(f"{what} {path} is not under the dataset root {root}") from None
