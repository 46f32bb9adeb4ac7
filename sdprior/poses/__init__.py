"""Ego poses from datasets and files, as (N, 3) float64 arrays: city x, y (metres), yaw (degrees CCW from east).

- :class:`~sdprior.poses.nuscenes.NuScenesPoses`: nuScenes samples (LIDAR_TOP key-frame ego pose, location).
- :class:`~sdprior.poses.av2.AV2Log`, :func:`~sdprior.poses.av2.iter_av2_logs`: Argoverse 2 logs.
- :func:`~sdprior.poses.generic.read_pose_file`: CSV (``x,y,yaw_deg[,city][,sample_id]``) or ``.npy``.

Both dataset readers follow :class:`~sdprior.poses.poseset.PoseSource` and return a
:class:`~sdprior.poses.poseset.PoseSet` (poses, city per row, sample ids). Importing this package loads
only numpy: the readers import pyarrow, ijson and tqdm when they first read.
"""

from __future__ import annotations

from .av2 import AV2Log, find_av2_log_dirs, iter_av2_logs
from .check import as_poses, as_sample_indices
from .generic import read_pose_file
from .nuscenes import NuScenesPoses
from .poseset import PoseSet, PoseSource, as_pose_set
from .quaternion import quaternion_from_yaw, yaw_deg_from_quaternion

__all__ = [
    "AV2Log",
    "NuScenesPoses",
    "PoseSet",
    "PoseSource",
    "as_pose_set",
    "as_poses",
    "as_sample_indices",
    "find_av2_log_dirs",
    "iter_av2_logs",
    "quaternion_from_yaw",
    "read_pose_file",
    "yaw_deg_from_quaternion",
]
