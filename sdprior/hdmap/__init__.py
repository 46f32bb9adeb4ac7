"""HD-map ground truth: nuScenes map expansion and Argoverse 2 log maps -> :class:`HDMap` (city frame).

``load_hdmap(src)`` accepts a nuScenes map expansion ``.json`` file, an Argoverse 2 log directory
(or its ``map/`` directory) or an AV2 map archive ``log_map_archive_*.json``. See
:mod:`sdprior.hdmap.nuscenes` and :mod:`sdprior.hdmap.av2` for how each class is built, and
:func:`sdprior.hdmap.sampling.sample_lane_poses` for training poses along the lanes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import HDMapError
from .av2 import ARCHIVE_GLOB, read_av2_map
from .geometry import Box
from .model import CLASSES, HDMap
from .nuscenes import read_nuscenes_map
from .sampling import sample_lane_poses

__all__ = ["CLASSES", "HDMap", "load_hdmap", "read_av2_map", "read_nuscenes_map", "sample_lane_poses"]


def load_hdmap(src: str | Path, box: Box | None = None, ped_crossing_mode: str = "outline", **options: Any) -> HDMap:
    """Read an HD map; the format is told from ``src`` (file name, directory layout).

    ``box`` (xmin, ymin, xmax, ymax, city-frame metres) restricts the geometry to a query box;
    ``ped_crossing_mode`` is ``"outline"`` or ``"edges"``; further ``options`` go to the reader.
    """
    path = Path(src)
    expansion = path / "maps" / "expansion"
    if path.is_dir() and expansion.is_dir():
        names = ", ".join(sorted(p.name for p in expansion.glob("*.json"))) or "none"
        raise HDMapError(f"{path} is a nuScenes dataroot: pass one map file of {expansion} ({names})")
    if path.is_dir() or path.match(ARCHIVE_GLOB):
        return read_av2_map(path, box=box, ped_crossing_mode=ped_crossing_mode, **options)
    if path.suffix.lower() == ".json":
        return read_nuscenes_map(path, box=box, ped_crossing_mode=ped_crossing_mode, **options)
    if not path.exists():
        raise HDMapError(f"HD map not found: {path}")
    raise HDMapError(
        f"{path}: unknown HD-map format (expected a nuScenes map expansion .json, an Argoverse 2 log directory "
        f"or its {ARCHIVE_GLOB})"
    )
