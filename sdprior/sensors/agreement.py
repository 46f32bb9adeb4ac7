"""Do LiDAR points and an HD map line up? Points-on-road statistics of one sample.

Ground returns (within ``ground_m`` of the lowest point of their ``cell_m`` cell: the road and
pavement surface, wherever the ground is tilted) should fall in the map's drivable area far more often
than elevated returns (more than ``elevated_m`` above it: buildings, trees, poles, vehicles) do. For a map
that lines up with the sweep the ratio (``contrast``) is well above 1; for a misplaced map it drops
towards 1 or below (measured on the real Argoverse 2 sweep at 60 x 30 m: 1.86 aligned; 0.83 and 1.02
with the map turned 90 and 180 degrees about the ego; 0.76 and 1.52 moved 10 m across the road). A
shift along a straight road is invisible to it (2.42 moved 10 m along it): a sanity check of a picture,
not an alignment measure (:mod:`sdprior.align` is that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..grid import EgoGrid


@dataclass(frozen=True)
class RoadAgreement:
    """Fractions of the patch's ground and elevated points inside the drivable area, their counts, and
    ``contrast`` = ground_on_road / elevated_on_road."""

    ground_on_road: float
    elevated_on_road: float
    ground_points: int
    elevated_points: int

    @property
    def contrast(self) -> float:
        return self.ground_on_road / self.elevated_on_road if self.elevated_on_road > 0 else float("inf")


def height_above_local_ground(points: np.ndarray, cell_m: float = 2.0) -> np.ndarray:
    """z minus the lowest z of the point's ``cell_m`` x ``cell_m`` cell (metres, >= 0)."""
    key = np.floor(np.asarray(points[:, :2], dtype=np.float64) / cell_m).astype(np.int64)
    _, cell = np.unique(key, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    lowest = np.full(cell.max() + 1 if cell.size else 0, np.inf)
    np.minimum.at(lowest, cell, points[:, 2].astype(np.float64))
    return points[:, 2] - lowest[cell]


def road_agreement(
    points: np.ndarray,
    drivable_area: object,
    pose: np.ndarray,
    grid: EgoGrid,
    ground_m: float = 0.2,
    elevated_m: float = 1.5,
    cell_m: float = 2.0,
) -> RoadAgreement:
    """Statistics of the points (ego frame) inside the patch of ``grid``, with the drivable area (a
    shapely geometry in the city frame) placed by ``pose`` (city x, y metres, yaw degrees CCW from east)."""
    import shapely

    inside = (np.abs(points[:, 0]) < grid.range_x / 2) & (np.abs(points[:, 1]) < grid.range_y / 2)
    q = points[inside].astype(np.float64)
    x0, y0, yaw = (float(v) for v in pose)
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    on_road = shapely.contains_xy(drivable_area, x0 + c * q[:, 0] - s * q[:, 1], y0 + s * q[:, 0] + c * q[:, 1])
    height = height_above_local_ground(q, cell_m) if len(q) else np.zeros(0)
    ground, elevated = height < ground_m, height > elevated_m
    return RoadAgreement(
        float(on_road[ground].mean()) if ground.any() else 0.0,
        float(on_road[elevated].mean()) if elevated.any() else 0.0,
        int(ground.sum()),
        int(elevated.sum()),
    )
