"""Geometric invariance of the rasterisers: the raster only depends on the world as seen from the ego.

Moving and rotating the world and the pose together (a rigid motion of the city frame) leaves the ego
frame coordinates unchanged up to floating-point rounding (~1e-9 px). The fixed-point coordinates handed
to OpenCV (1/256 px) can then differ only where a coordinate sits on a rounding tie, so we allow at
most 0.1% of the lit pixels (+2) to differ for arbitrary rotations and at most 2 pixels for rotations
by multiples of 90°.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.raster import rasterize, rasterize_hdmap
from sdprior.store import SDMap


def random_world(seed: int, n_lines: int) -> list[np.ndarray]:
    """Polylines of 2-6 vertices near the origin (city metres); the first crosses the origin's area, so
    every pose of ``pose_strategy`` sees at least one line."""
    rng = np.random.default_rng(seed)
    lines = [
        np.cumsum(rng.uniform(-40, 40, (rng.integers(2, 7), 2)), axis=0) + rng.uniform(-50, 50, 2)
        for _ in range(n_lines)
    ]
    lines[0] = np.array([[-100.0, rng.uniform(-10, 10)], [100.0, rng.uniform(-10, 10)]])
    return lines


def moved(lines, pose, angle_deg, shift):
    """World and pose after rotating by ``angle_deg`` about the origin and translating by ``shift``."""
    theta = np.radians(angle_deg)
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    new_lines = [line @ rotation.T + shift for line in lines]
    position = rotation @ np.asarray(pose[:2]) + shift
    return new_lines, np.array([position[0], position[1], pose[2] + angle_deg])


def differing(a: np.ndarray, b: np.ndarray) -> int:
    return int((a != b).sum())


pose_strategy = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-180, 180))
shift_strategy = st.tuples(st.floats(-5e4, 5e4), st.floats(-5e4, 5e4)).map(np.array)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    pose=pose_strategy,
    angle=st.floats(-360, 360),
    shift=shift_strategy,
    channels=st.sampled_from(["skeleton", "direction"]),
)
def test_sd_raster_invariant_under_rigid_motion(seed, pose, angle, shift, channels):
    lines = random_world(seed, 6)
    new_lines, new_pose = moved(lines, pose, angle, shift)
    kwargs = dict(channels=channels, n_direction_classes=36, noise_xy_m=1.5, noise_yaw_deg=2.0, seed=seed)
    before = rasterize(SDMap.from_lines(lines), pose, **kwargs)
    after = rasterize(SDMap.from_lines(new_lines), new_pose, **kwargs)
    assert before.any()
    assert differing(before, after) <= 0.001 * before.sum() + 2


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), pose=pose_strategy, quarter=st.integers(-4, 4), shift=shift_strategy)
def test_sd_raster_invariant_under_quarter_turns(seed, pose, quarter, shift):
    lines = random_world(seed, 6)
    new_lines, new_pose = moved(lines, pose, 90.0 * quarter, shift)
    before = rasterize(SDMap.from_lines(lines), pose, channels="category")
    after = rasterize(SDMap.from_lines(new_lines), new_pose, channels="category")
    assert before.any()
    assert differing(before, after) <= 2


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), pose=pose_strategy, angle=st.floats(-360, 360), shift=shift_strategy)
def test_distance_raster_invariant_under_rigid_motion(seed, pose, angle, shift):
    lines = random_world(seed, 4)
    new_lines, new_pose = moved(lines, pose, angle, shift)
    before = rasterize(SDMap.from_lines(lines), pose, channels="distance")
    after = rasterize(SDMap.from_lines(new_lines), new_pose, channels="distance")
    assert (before == 0).any()
    # a differing skeleton pixel changes distances nearby by at most one pixel (0.3 m)
    assert np.abs(before - after).max() <= 0.3 + 1e-5
    assert (np.abs(before - after) > 1e-4).mean() <= 0.01


@dataclass(eq=False)
class TinyHDMap:
    class_lines: dict[str, list[np.ndarray]] = field(default_factory=dict)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), pose=pose_strategy, angle=st.floats(-360, 360), shift=shift_strategy)
def test_hd_raster_invariant_under_rigid_motion(seed, pose, angle, shift):
    lines = random_world(seed, 6)
    new_lines, new_pose = moved(lines, pose, angle, shift)

    def hd(world):
        return TinyHDMap({"divider": world[:2], "ped_crossing": world[2:4], "boundary": world[4:]})

    before = rasterize_hdmap(hd(lines), pose, instances=True, directions=True)
    after = rasterize_hdmap(hd(new_lines), new_pose, instances=True, directions=True)
    lit = before.semantic.sum()
    assert lit > 0
    for a, b in zip(
        (before.semantic, before.instances, before.directions), (after.semantic, after.instances, after.directions)
    ):
        assert differing(a, b) <= 0.001 * lit + 2
