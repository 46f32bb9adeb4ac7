"""The samples of a cache and the HD map of each: nuScenes samples (all, an official split or a scene
list), AV2 lidar sweeps, a pose file, or poses along an HD map's lanes (:func:`select_samples` picks one
source). Each :class:`CacheSamples` says how it was selected (``selection``, recorded in the manifest)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..grid import positive_float, positive_int
from ..poses.poseset import PoseSet
from .resources import DEFAULT_MAX_SAMPLES, check_sample_count

#: ``hdmap=AUTO``: each sample's own map (nuScenes: its location's map expansion; AV2: its log's map)
AUTO = "auto"

#: AV2 lidar sweeps are matched to the nearest ego pose within this tolerance (poses come at > 100 Hz)
AV2_POSE_TOLERANCE_NS = 50_000_000


@dataclass
class CacheSamples:
    """What to cache: the samples and, per sample, the HD-map source of its targets (``None``: SD only).

    An HD-map source is a nuScenes map-expansion JSON or an AV2 log directory (see :func:`sdprior.load_hdmap`).
    ``selection`` (JSON-ready, ``None``: not known) says how the samples were chosen -- its ``source``
    (``nuscenes``, ``av2``, ``poses``, ``lane_poses``) and that source's options, e.g. a nuScenes split
    and its scenes; :func:`~sdprior.cache.build_cache` records it in the manifest.
    """

    samples: PoseSet
    hd_sources: list[str] | None = None
    selection: dict[str, Any] | None = None

    def __len__(self) -> int:
        return len(self.samples)


def _same_map(samples: PoseSet, hdmap: str | Path | None) -> list[str] | None:
    return None if hdmap is None else [str(hdmap)] * len(samples)


def nuscenes_samples(
    dataroot: str | Path,
    version: str | None = None,
    hdmap: str | Path | None = None,
    split: str | None = None,
    scenes_file: str | Path | None = None,
) -> CacheSamples:
    """The samples (LIDAR_TOP key frames) of a nuScenes ``version`` (default: the only one under
    ``dataroot``): every one, those of the official ``split`` (``train``, ``val``, ``mini_val``...; see
    :mod:`sdprior.poses.nuscenes_splits`: scenes of the split the dataroot lacks are skipped with a
    warning, none there is an error), or those of the scenes ``scenes_file`` lists (one name or token a
    line; every one must be in the dataroot). ``hdmap=AUTO``: each sample's location map,
    ``<dataroot>/maps/expansion/<location>.json``."""
    from ..hdmap.nuscenes import map_expansion_path
    from ..poses.nuscenes import NuScenesPoses
    from ..poses.nuscenes_splits import select_scene_list, select_split, split_scenes

    if split is not None and scenes_file is not None:
        raise ConfigError("give split or scenes_file, not both")
    if split is not None:
        split_scenes(split)  # an unknown name before any table is read
    poses = NuScenesPoses(dataroot, version)
    selection: dict[str, Any] = {
        "source": "nuscenes",
        "dataroot": str(Path(dataroot).absolute()),
        "version": poses.version,
        "split": None,
        "scenes_file": None,
        "scenes": None,
    }
    if split is None and scenes_file is None:
        samples = poses.pose_set()
    else:
        chosen = select_split(poses, split) if split is not None else select_scene_list(poses, str(scenes_file))
        samples = poses.pose_set(chosen.sample_tokens)
        selection.update(chosen.to_dict())
    if hdmap == AUTO:
        hd = [str(map_expansion_path(dataroot, str(city))) for city in samples.cities]
        return CacheSamples(samples, hd, selection)
    return CacheSamples(samples, _same_map(samples, hdmap), selection)


def av2_samples(root: str | Path, stride: int = 1, hdmap: str | Path | None = None) -> CacheSamples:
    """Every ``stride``-th lidar sweep of every Argoverse 2 log under ``root`` (a split, the dataset root
    or one log; every pose where a log has no ``sensors/lidar/``), each matched to the nearest ego pose
    within :data:`AV2_POSE_TOLERANCE_NS`. ``hdmap=AUTO``: each log's own map."""
    from ..poses.av2 import iter_av2_logs

    stride = positive_int("stride", stride)
    parts: list[PoseSet] = []
    log_dirs: list[str] = []
    for log in iter_av2_logs(root):
        part = log.pose_set(log.sweep_timestamps()[::stride], tolerance_ns=AV2_POSE_TOLERANCE_NS)
        parts.append(part)
        log_dirs += [str(log.log_dir)] * len(part)
    samples = PoseSet.concatenate(parts)
    selection = {"source": "av2", "root": str(Path(root).absolute()), "stride": stride}
    if hdmap == AUTO:
        return CacheSamples(samples, log_dirs, selection)
    return CacheSamples(samples, _same_map(samples, hdmap), selection)


def pose_file_samples(pose_file: str | Path, hdmap: str | Path | None = None) -> CacheSamples:
    """The poses of a ``.csv`` (x, y, yaw_deg[, city][, sample_id]) or ``.npy`` (N, 3) file."""
    from ..poses.generic import read_pose_file

    if hdmap == AUTO:
        raise ConfigError(
            "hdmap 'auto' (each sample's own map) needs nuScenes or AV2 samples; give the HD map of the pose file"
        )
    samples = read_pose_file(pose_file)
    return CacheSamples(
        samples, _same_map(samples, hdmap), {"source": "poses", "path": str(Path(pose_file).absolute())}
    )


def lane_samples(
    hdmap: str | Path, lane_spacing_m: float, seed: int = 0, max_samples: int | None = DEFAULT_MAX_SAMPLES
) -> CacheSamples:
    """Poses every ``lane_spacing_m`` metres along the lane centre lines of ``hdmap`` (lane heading; start
    offsets drawn from ``seed``), ids ``lane000000``...; their HD targets come from that same map.

    More than ``max_samples`` poses (estimated from the lanes' length, before any is made; ``None``: no
    limit) are refused with :class:`ConfigError`."""
    from ..hdmap import load_hdmap, sample_lane_poses

    lane_spacing_m = positive_float("lane_spacing_m", lane_spacing_m)
    if hdmap == AUTO:
        raise ConfigError("lane_spacing_m needs hdmap: the HD map whose lanes to sample ('auto' names no map)")
    loaded = load_hdmap(hdmap)
    length = sum(float(np.hypot(*np.diff(np.asarray(line), axis=0).T).sum()) for line in loaded.lane_centerlines)
    estimate = int(length / lane_spacing_m) + len(loaded.lane_centerlines)
    check_sample_count(
        estimate, max_samples, f"lane_spacing_m {lane_spacing_m:g} over {length / 1000:,.1f} km of lanes"
    )
    poses = sample_lane_poses(loaded, spacing_m=lane_spacing_m, seed=seed)
    ids = [f"lane{i:06d}" for i in range(len(poses))]
    samples = PoseSet(np.asarray(poses, dtype=np.float64).reshape(-1, 3), [loaded.city] * len(poses), ids)
    selection = {
        "source": "lane_poses",
        "hdmap": str(Path(hdmap).absolute()),
        "spacing_m": lane_spacing_m,
        "seed": seed,
    }
    return CacheSamples(samples, _same_map(samples, hdmap), selection)


def select_samples(
    *,
    dataroot: str | Path | None = None,
    version: str | None = None,
    av2_root: str | Path | None = None,
    stride: int = 1,
    pose_file: str | Path | None = None,
    lane_spacing_m: float | None = None,
    hdmap: str | Path | None = None,
    seed: int = 0,
    max_samples: int | None = DEFAULT_MAX_SAMPLES,
    split: str | None = None,
    scenes_file: str | Path | None = None,
) -> CacheSamples:
    """The samples of exactly one source (``dataroot``, ``av2_root``, ``pose_file`` or ``lane_spacing_m``)
    with the HD map of each: ``hdmap`` (a source for every sample), :data:`AUTO` or ``None`` (SD only).

    See :func:`nuscenes_samples`, :func:`av2_samples`, :func:`pose_file_samples`, :func:`lane_samples`;
    ``lane_spacing_m`` needs ``hdmap`` and uses ``seed`` for its start offsets; more than
    ``max_samples`` lane poses are refused before they are made. ``split`` (an official nuScenes split)
    or ``scenes_file`` (a scene list) narrows ``dataroot`` to some of its scenes; they go with no other
    source (an Argoverse 2 split is a directory: give it as ``av2_root``).
    """
    given = {
        "dataroot": dataroot,
        "av2_root": av2_root,
        "pose_file": pose_file,
        "lane_spacing_m": lane_spacing_m,
    }
    sources = [name for name, value in given.items() if value is not None and value != ""]
    if len(sources) > 1:
        raise ConfigError(f"give one sample source, not several ({', '.join(sources)})")
    _check_scene_selection(sources, split, scenes_file)
    if not sources:
        raise ConfigError("no samples: give dataroot, av2_root, pose_file or lane_spacing_m")
    if dataroot:
        return nuscenes_samples(dataroot, version, hdmap, split, scenes_file)
    if av2_root:
        return av2_samples(av2_root, stride, hdmap)
    if pose_file:
        return pose_file_samples(pose_file, hdmap)
    if hdmap is None:
        raise ConfigError("lane_spacing_m needs hdmap: the HD map whose lanes to sample")
    assert lane_spacing_m is not None
    return lane_samples(hdmap, lane_spacing_m, seed, max_samples)


def _check_scene_selection(sources: list[str], split: str | None, scenes_file: str | Path | None) -> None:
    """``split`` / ``scenes_file`` select scenes of a nuScenes dataroot: refused with any other source."""
    if split is not None and scenes_file is not None:
        raise ConfigError("give split or scenes_file, not both")
    if split is None and scenes_file is None:
        return
    what = f"split {split!r}" if split is not None else f"the scene list {scenes_file}"
    if not sources:
        raise ConfigError(f"{what} selects scenes of a nuScenes dataroot: give dataroot")
    if sources == ["av2_root"]:
        raise ConfigError(
            f"{what} selects scenes of a nuScenes dataroot, not Argoverse 2 logs: an Argoverse 2 split is a "
            "directory, give it as av2_root (e.g. av2/sensor/val)"
        )
    if sources != ["dataroot"]:
        raise ConfigError(
            f"{what} selects scenes of a nuScenes dataroot; {sources[0]} is a sample source of its own: "
            "give one of them"
        )
