"""Ego poses from datasets and files, as (N, 3) float64 arrays: city x, y (metres), yaw (degrees CCW from east).

- :class:`~sdprior.poses.nuscenes.NuScenesPoses`: nuScenes samples (LIDAR_TOP key-frame ego pose, location).
- :class:`~sdprior.poses.av2.AV2Log`, :func:`~sdprior.poses.av2.iter_av2_logs`: Argoverse 2 logs.
- :func:`~sdprior.poses.generic.read_pose_file`: CSV (``x,y,yaw_deg[,city][,sample_id]``) or ``.npy``.

Every reader can return a :class:`~sdprior.poses.poseset.PoseSet` (poses, city per row, sample ids).
Names are imported lazily, so ``import sdprior.poses`` stays cheap.
"""

from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    "PoseSet": "sdprior.poses.poseset",
    "as_pose_set": "sdprior.poses.poseset",
    "NuScenesPoses": "sdprior.poses.nuscenes",
    "AV2Log": "sdprior.poses.av2",
    "iter_av2_logs": "sdprior.poses.av2",
    "find_av2_log_dirs": "sdprior.poses.av2",
    "read_pose_file": "sdprior.poses.generic",
    "yaw_deg_from_quaternion": "sdprior.poses.quaternion",
    "quaternion_from_yaw": "sdprior.poses.quaternion",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
