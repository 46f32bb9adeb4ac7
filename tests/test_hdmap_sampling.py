"""Lane-pose sampling: poses on the centre lines, yaw along them, spacing and seeds."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from conftest import AV2_LOG, one_line_message
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.errors import ConfigError
from sdprior.hdmap import HDMap, load_hdmap, sample_lane_poses


def _map(lines, types=None) -> HDMap:
    lines = [np.asarray(line, dtype=np.float64) for line in lines]
    return HDMap({}, lines, (0.0, 0.0, 1.0, 1.0), lane_types=list(types) if types else [])


def _check_on_line(line: np.ndarray, poses: np.ndarray, spacing: float) -> None:
    geom = shapely.linestrings(line)
    pts = shapely.points(poses[:, :2])
    assert shapely.distance(geom, pts).max() < 1e-7
    s = shapely.line_locate_point(geom, pts)
    assert np.allclose(np.diff(s), spacing, atol=1e-6)
    assert 0 <= s[0] < spacing + 1e-9 and s[-1] <= geom.length + 1e-9
    assert geom.length - s[-1] < spacing + 1e-6  # no room for one more pose
    # yaw is the heading of the segment the pose lies on (either neighbour at a vertex)
    seg = np.diff(line, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    heading = np.degrees(np.arctan2(seg[:, 1], seg[:, 0]))
    ok = np.zeros(len(poses), dtype=bool)
    for side in ("left", "right"):
        idx = np.clip(np.searchsorted(cum, s, side=side) - 1, 0, len(seg) - 1)
        diff = (poses[:, 2] - heading[idx] + 180.0) % 360.0 - 180.0
        ok |= np.abs(diff) < 1e-6
    assert ok.all()


decimetres = st.integers(-2000, 2000).map(lambda v: v / 10.0)  # distinct vertices are >= 0.1 m apart
polylines = st.lists(st.tuples(decimetres, decimetres), min_size=2, max_size=8, unique=True).map(np.array)


@settings(max_examples=40, deadline=None)
@given(line=polylines, spacing=st.floats(0.5, 20.0), seed=st.integers(0, 2**31))
def test_poses_lie_on_the_line_every_spacing(line, spacing, seed):
    poses = sample_lane_poses(_map([line]), spacing_m=spacing, seed=seed)
    assert poses.shape[1] == 3 and poses.dtype == np.float64
    assert (poses[:, 2] >= -180).all() and (poses[:, 2] <= 180).all()
    if len(poses):
        _check_on_line(line, poses, spacing)


def test_real_av2_lanes():
    hdmap = load_hdmap(AV2_LOG)
    poses = sample_lane_poses(hdmap, spacing_m=5.0, seed=3)
    total = sum(shapely.length(shapely.linestrings(line)) for line in hdmap.lane_centerlines)
    # each lane yields floor((L - offset) / spacing) + 1 poses: about total / spacing overall
    assert abs(len(poses) - total / 5.0) < len(hdmap.lane_centerlines)
    # lane by lane (one lane per map, so each lane's start offset is the first draw of the seed)
    for line in hdmap.lane_centerlines[:40]:
        lane_poses = sample_lane_poses(_map([line]), 5.0, seed=3)
        if len(lane_poses):
            _check_on_line(line, lane_poses, 5.0)
    lines = shapely.multilinestrings([shapely.linestrings(line) for line in hdmap.lane_centerlines])
    assert shapely.distance(lines, shapely.points(poses[:, :2])).max() < 1e-7


def test_seed_reproducible_and_varies():
    hdmap = load_hdmap(AV2_LOG)
    a = sample_lane_poses(hdmap, 5.0, seed=7)
    assert np.array_equal(a, sample_lane_poses(hdmap, 5.0, seed=7))
    assert not np.array_equal(a[:50], sample_lane_poses(hdmap, 5.0, seed=8)[:50])


def test_jitter_moves_position_only():
    line = np.array([[0.0, 0.0], [5000.0, 0.0]])
    plain = sample_lane_poses(_map([line]), 1.0, seed=1)
    noisy = sample_lane_poses(_map([line]), 1.0, seed=1, jitter_m=0.5)
    assert np.array_equal(plain[:, 2], noisy[:, 2])
    delta = noisy[:, :2] - plain[:, :2]
    assert np.all(np.abs(delta.mean(axis=0)) < 0.05)
    assert np.allclose(delta.std(axis=0), 0.5, rtol=0.05)


def test_lane_type_filter_and_short_lanes():
    hdmap = _map([[[0, 0], [100, 0]], [[0, 10], [0, 110]], [[0, 0], [0.5, 0]]], ["VEHICLE", "BIKE", "VEHICLE"])
    poses = sample_lane_poses(hdmap, 10.0, seed=0, lane_types={"VEHICLE"})
    assert np.allclose(poses[:, 1], 0.0) and np.allclose(poses[:, 2], 0.0)
    assert len(poses) in (10, 11)  # the 0.5 m lane gets at most one pose
    assert sample_lane_poses(_map([]), 5.0).shape == (0, 3)


@pytest.mark.parametrize(
    "kwargs",
    [{"spacing_m": 0.0}, {"spacing_m": -1.0}, {"spacing_m": float("nan")}, {"jitter_m": -1.0}, {"jitter_m": "x"}],
)
def test_bad_arguments_name_the_parameter(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ConfigError, match=f"^{name} must be a") as info:
        sample_lane_poses(_map([[[0, 0], [10, 0]]]), **kwargs)
    one_line_message(info)
