"""The one ego grid under the rasterisers: EgoGrid's ego <-> pixel rule, the engine drawing by it, and the
PoseNoise rule the SD rasteriser applies."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sdprior.errors import ConfigError
from sdprior.grid import EgoGrid, PoseNoise
from sdprior.raster import rasterize
from sdprior.store import SDMap

grids = st.sampled_from(
    [EgoGrid(), EgoGrid.make((60, 30), 0.15), EgoGrid.make((240, 60), 0.3), EgoGrid.make((0.9, 0.3), 0.1)]
)


@given(grid=grids, u=st.floats(0, 1), v=st.floats(0, 1))
def test_ego_to_pixel_to_ego_round_trip(grid, u, v):
    """A pixel centre maps to its (column + 0.5, row + 0.5); continuous pixel coordinates go back exactly."""
    row, col = int(u * (grid.height - 1)), int(v * (grid.width - 1))
    centre = grid.pixel_to_ego(row, col)
    np.testing.assert_allclose(grid.ego_to_pixel(centre), [col + 0.5, row + 0.5], atol=1e-9)
    xy = np.array([(v - 0.5) * grid.range_x, (u - 0.5) * grid.range_y])
    column, row_f = grid.ego_to_pixel(xy)
    back = grid.pixel_to_ego(row_f - 0.5, column - 0.5)  # pixel_to_ego takes pixel indices (centres)
    np.testing.assert_allclose(back, xy, atol=1e-9)
    assert grid.column_x()[col] == pytest.approx(centre[0]) and grid.row_y()[row] == pytest.approx(centre[1])


@given(grid=grids, u=st.floats(0.05, 0.95), v=st.floats(0.05, 0.95), yaw=st.floats(-180, 180))
def test_the_rasteriser_draws_a_point_in_the_pixel_the_grid_names(grid, u, v, yaw):
    """A tiny segment centred on a pixel centre (ego frame) lights that pixel, whatever the pose."""
    row, col = int(u * grid.height), int(v * grid.width)
    ego = grid.pixel_to_ego(row, col)
    theta = np.radians(yaw)
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    pose = np.array([100.0, -50.0, yaw])
    centre = rotation @ ego + pose[:2]
    half = 0.1 * grid.resolution * (rotation @ [1.0, 0.0])
    sdmap = SDMap.from_lines([np.stack([centre - half, centre + half])])
    plane = rasterize(sdmap, pose, range_m=grid.range_m, resolution=grid.resolution, thickness_px=1)[0, 0]
    lit = np.argwhere(plane)
    assert plane[row, col] == 1 and np.abs(lit - [row, col]).max() <= 1


def test_pose_noise_is_the_seeded_rule_and_moves_the_drawn_pose():
    """Row r of sample index i draws default_rng([seed, i]).standard_normal(3) x (xy, xy, yaw); the offset
    is in the pose's own ego frame (forward, left)."""
    noise = PoseNoise(2.0, 3.0, seed=7)
    indices = [4, 9, 4]
    expected = np.array([np.random.default_rng([7, i]).standard_normal(3) for i in indices]) * [2.0, 2.0, 3.0]
    np.testing.assert_array_equal(noise.offsets(indices), expected)
    poses = np.array([[0.0, 0.0, 90.0], [10.0, 5.0, 0.0], [0.0, 0.0, 90.0]])
    moved = noise.apply(poses, indices)
    # heading north, forward is +y and left is -x
    np.testing.assert_allclose(moved[0], [-expected[0, 1], expected[0, 0], 90.0 + expected[0, 2]], atol=1e-12)
    np.testing.assert_array_equal(moved[0], moved[2])  # same sample index, same noise
    # the rasteriser draws exactly the moved poses
    sdmap = SDMap.from_lines([np.array([[-200.0, 3.0], [200.0, 3.0]]), np.array([[-20.0, -100.0], [30.0, 100.0]])])
    drawn = rasterize(sdmap, poses, sample_indices=indices, noise=noise)
    np.testing.assert_array_equal(drawn, rasterize(sdmap, moved))
    np.testing.assert_array_equal(
        drawn, rasterize(sdmap, poses, sample_indices=indices, noise_xy_m=2.0, noise_yaw_deg=3.0, seed=7)
    )
    assert not np.array_equal(drawn, rasterize(sdmap, poses))


def test_a_grid_is_validated_once_for_every_raster():
    with pytest.raises(ConfigError, match="whole number"):
        EgoGrid.make((100, 60), 0.7)
    sdmap = SDMap.from_lines([np.array([[-200.0, 0.0], [200.0, 0.0]])])
    with pytest.raises(ConfigError, match="range_m"):
        rasterize(sdmap, [0, 0, 0], range_m=(100, 60), resolution=0.7)
