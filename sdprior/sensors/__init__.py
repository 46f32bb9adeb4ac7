"""Sensors, torch-free: raw sweep files, nuScenes sensor tables, SE(3) transforms, LiDAR point clouds.

- :mod:`~sdprior.sensors.se3`: rigid transforms as 4x4 matrices (quaternions [w, x, y, z]).
- :mod:`~sdprior.sensors.nuscenes_tables`: sample_data / calibrated_sensor / ego_pose of some channels
  (shared by every sensor reader).
- :mod:`~sdprior.sensors.pointfiles`: nuScenes ``.pcd.bin`` and Argoverse 2 lidar ``.feather`` files.
- :mod:`~sdprior.sensors.recipe`: :class:`LidarRecipe` (what a loader needs to read one sample's points
  later, without the tables) and :func:`read_recipe`.
- :mod:`~sdprior.sensors.lidar`: :func:`read_nuscenes_sweeps`, :func:`read_av2_sweeps` -> (N, 5) float32
  x, y, z, intensity, dt in the sample's ego frame.
- :mod:`~sdprior.sensors.cameras`: :class:`CameraFrame` (one camera's image, calibration and ego motion),
  :func:`nuscenes_cameras`, :func:`av2_cameras`.
- :mod:`~sdprior.sensors.images`: :func:`read_image`, :func:`resize_image`, :func:`read_resized` (reduced
  decode + resize, intrinsic adjusted).
- :mod:`~sdprior.sensors.ground_projection`: :func:`ground_pixel_maps` / :func:`ipm`, the ground plane as
  the cameras see it.
"""

from __future__ import annotations

from .cameras import CameraFrame as CameraFrame
from .cameras import av2_cameras as av2_cameras
from .cameras import nuscenes_cameras as nuscenes_cameras
from .ground_projection import ground_pixel_maps as ground_pixel_maps
from .ground_projection import ipm as ipm
from .images import read_image as read_image
from .images import read_resized as read_resized
from .images import resize_image as resize_image
from .lidar import av2_recipe as av2_recipe
from .lidar import nuscenes_recipe as nuscenes_recipe
from .lidar import read_av2_sweeps as read_av2_sweeps
from .lidar import read_nuscenes_sweeps as read_nuscenes_sweeps
from .nuscenes_tables import NuScenesSensorTables as NuScenesSensorTables
from .nuscenes_tables import SampleData as SampleData
from .recipe import LidarRecipe as LidarRecipe
from .recipe import read_recipe as read_recipe

__all__ = [
    "CameraFrame",
    "LidarRecipe",
    "NuScenesSensorTables",
    "SampleData",
    "av2_cameras",
    "av2_recipe",
    "ground_pixel_maps",
    "ipm",
    "nuscenes_cameras",
    "nuscenes_recipe",
    "read_av2_sweeps",
    "read_image",
    "read_nuscenes_sweeps",
    "read_recipe",
    "read_resized",
    "resize_image",
]
