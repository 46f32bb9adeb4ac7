"""HD-map ground truth: nuScenes map expansion and Argoverse 2 log maps -> :class:`HDMap` (city frame).

``load_hdmap(src)`` accepts a nuScenes map expansion ``.json`` file, an Argoverse 2 log directory
(or its ``map/`` directory) or an AV2 map archive ``log_map_archive_*.json``. See
:mod:`sdprior.hdmap.nuscenes` and :mod:`sdprior.hdmap.av2` for how each class is built, and
:func:`sdprior.hdmap.sampling.sample_lane_poses` for training poses along the lanes. Where the maps
lie: :func:`map_expansion_path` (a nuScenes location's file), :func:`find_archive` /
:func:`parse_archive_name` (an AV2 log's archive and its city).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ..classes import CLASSES
from ..errors import ConfigError, HDMapError
from .av2 import ARCHIVE_GLOB, AV2MapOptions, find_archive, parse_archive_name, read_av2_map
from .geometry import Box
from .model import HDMap
from .nuscenes import map_expansion_dir, map_expansion_path, read_nuscenes_map
from .sampling import sample_lane_poses

if TYPE_CHECKING:
    from typing_extensions import Unpack

__all__ = [
    "CLASSES",
    "AV2MapOptions",
    "Box",
    "HDMap",
    "find_archive",
    "load_hdmap",
    "map_expansion_dir",
    "map_expansion_path",
    "parse_archive_name",
    "read_av2_map",
    "read_nuscenes_map",
    "sample_lane_poses",
]


def load_hdmap(
    src: str | Path,
    box: Box | None = None,
    ped_crossing_mode: str = "outline",
    **av2_options: Unpack[AV2MapOptions],
) -> HDMap:
    """Read an HD map; the format is told from ``src`` (file name, directory layout).

    ``box`` (xmin, ymin, xmax, ymax, city-frame metres) restricts the geometry to a query box;
    ``ped_crossing_mode`` is ``"outline"`` or ``"edges"``. ``av2_options`` (``include_unmarked``,
    ``dedupe_tol_m``, ``boundary_tol_m``: :class:`~sdprior.hdmap.av2.AV2MapOptions`) tune the Argoverse 2
    dividers; a nuScenes map refuses them.
    """
    path = Path(src)
    expansion = map_expansion_dir(path)
    if path.is_dir() and expansion.is_dir():
        names = ", ".join(sorted(p.name for p in expansion.glob("*.json"))) or "none"
        raise HDMapError(f"{path} is a nuScenes dataroot: pass one map file of {expansion} ({names})")
    if path.is_dir() or path.match(ARCHIVE_GLOB):
        return read_av2_map(path, box=box, ped_crossing_mode=ped_crossing_mode, **av2_options)
    if path.suffix.lower() == ".json":
        if av2_options:
            raise ConfigError(
                f"{', '.join(av2_options)}: Argoverse 2 map option(s), not for the nuScenes map {path.name}"
            )
        return read_nuscenes_map(path, box=box, ped_crossing_mode=ped_crossing_mode)
    if not path.exists():
        raise HDMapError(f"HD map not found: {path}")
    raise HDMapError(
        f"{path}: unknown HD-map format (expected a nuScenes map expansion .json, an Argoverse 2 log directory "
        f"or its {ARCHIVE_GLOB})"
    )
