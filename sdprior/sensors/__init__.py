"""Sensors, torch-free: raw sweep files, nuScenes sensor tables, SE(3) transforms, LiDAR point clouds.

- :mod:`~sdprior.sensors.se3`: rigid transforms as 4x4 matrices (quaternions [w, x, y, z]).
- :mod:`~sdprior.sensors.nuscenes_tables`: sample_data / calibrated_sensor / ego_pose of some channels
  (shared by every sensor reader).
- :mod:`~sdprior.sensors.pointfiles`: nuScenes ``.pcd.bin`` and Argoverse 2 lidar ``.feather`` files.
- :mod:`~sdprior.sensors.recipe`: :class:`LidarRecipe` (what a loader needs to read one sample's points
  later, without the tables) and :func:`read_recipe`.
- :mod:`~sdprior.sensors.lidar`: :func:`read_nuscenes_sweeps`, :func:`read_av2_sweeps` -> (N, 5) float32
  x, y, z, intensity, dt in the sample's ego frame.
"""

from __future__ import annotations

from .lidar import av2_recipe as av2_recipe
from .lidar import nuscenes_recipe as nuscenes_recipe
from .lidar import read_av2_sweeps as read_av2_sweeps
from .lidar import read_nuscenes_sweeps as read_nuscenes_sweeps
from .nuscenes_tables import NuScenesSensorTables as NuScenesSensorTables
from .nuscenes_tables import SampleData as SampleData
from .recipe import LidarRecipe as LidarRecipe
from .recipe import read_recipe as read_recipe

__all__ = [
    "LidarRecipe",
    "NuScenesSensorTables",
    "SampleData",
    "av2_recipe",
    "nuscenes_recipe",
    "read_av2_sweeps",
    "read_nuscenes_sweeps",
    "read_recipe",
]
