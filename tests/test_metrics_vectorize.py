"""Masks → polylines (sdprior.metrics.vectorize): Zhang-Suen thinning and skeleton tracing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import one_line_message
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.errors import ShapeMismatchError
from sdprior.metrics import instance_mask_to_polylines, mask_to_polylines, thin, trace_skeleton


def draw(shape, polylines, thickness=5, closed=False):
    mask = np.zeros(shape, np.uint8)
    for pts in polylines:
        cv2.polylines(mask, [np.asarray(pts, np.int32)], closed, 1, thickness)
    return mask


def neighbours(mask: np.ndarray) -> np.ndarray:
    """Number of set 8-neighbours of each pixel."""
    p = np.pad(mask.astype(np.int32), 1)
    h, w = mask.shape
    return sum(p[1 + di : 1 + di + h, 1 + dj : 1 + dj + w] for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj)


def components(mask: np.ndarray) -> int:
    return cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)[0] - 1


def assert_connected_path(path: np.ndarray) -> None:
    steps = np.abs(np.diff(path, axis=0))
    assert steps.max(initial=1) <= 1 and (steps.sum(axis=1) > 0).all()


random_lines = st.lists(
    st.lists(st.tuples(st.integers(5, 114), st.integers(5, 54)), min_size=2, max_size=4), min_size=1, max_size=3
)


@settings(max_examples=30, deadline=None)
@given(lines=random_lines, thickness=st.integers(1, 7))
def test_thinning_is_thin_inside_and_keeps_connectivity(lines, thickness):
    mask = draw((60, 120), lines, thickness)
    skel = thin(mask)
    assert not (skel & (mask == 0)).any()
    # at most 2 px wide (2x2 blocks can remain where lines cross), never a filled 3x3 block
    assert not (neighbours(skel)[skel] == 8).any()
    assert components(skel) == components(mask)


@settings(max_examples=30, deadline=None)
@given(lines=random_lines, thickness=st.integers(1, 7))
def test_tracing_gives_8_connected_paths_covering_the_skeleton(lines, thickness):
    skel = thin(draw((60, 120), lines, thickness))
    paths = trace_skeleton(skel, spur_px=0, min_pixels=1)
    covered = np.zeros_like(skel)
    for path in paths:
        assert_connected_path(path)
        assert skel[path[:, 0], path[:, 1]].all()
        covered[path[:, 0], path[:, 1]] = True
    missed = skel & ~covered
    assert (neighbours(skel)[missed] >= 3).all()  # only pixels inside junction clusters may be left out


@pytest.mark.parametrize("end", [(89, 20), (89, 35), (60, 38)])
def test_thick_line_thins_to_one_pixel(end):
    skel = thin(draw((40, 100), [[(10, 5), end]], thickness=7))
    assert not (skel[:-1, :-1] & skel[1:, :-1] & skel[:-1, 1:] & skel[1:, 1:]).any()
    assert len(trace_skeleton(skel)) == 1


def test_straight_thick_line_is_one_ordered_polyline():
    mask = draw((40, 100), [[(10, 20), (89, 20)]], thickness=5)
    (path,) = trace_skeleton(thin(mask))
    assert_connected_path(path)
    assert (path[:, 0] == 20).all()
    assert sorted([path[0, 1], path[-1, 1]]) == pytest.approx([10, 89], abs=3)


def test_t_junction_gives_three_branches_meeting_at_a_pixel():
    mask = draw((60, 100), [[(5, 20), (94, 20)], [(50, 20), (50, 55)]], thickness=5)
    paths = trace_skeleton(thin(mask))
    assert len(paths) == 3
    ends = [tuple(p[0]) for p in paths] + [tuple(p[-1]) for p in paths]
    junction = max(set(ends), key=ends.count)
    assert ends.count(junction) == 3


def test_ring_is_a_closed_polyline():
    mask = np.zeros((80, 80), np.uint8)
    cv2.circle(mask, (40, 40), 25, 1, 5)
    (ring,) = trace_skeleton(thin(mask))
    assert (ring[0] == ring[-1]).all() and len(ring) > 100
    assert_connected_path(ring)


def test_short_spur_is_pruned_and_line_merged():
    mask = draw((40, 100), [[(5, 20), (94, 20)]], thickness=1)
    mask[17:20, 50] = 1  # a 3-px bump off the line
    skel = thin(mask)
    assert len(trace_skeleton(skel, spur_px=0)) == 3
    (line,) = trace_skeleton(skel, spur_px=5)
    assert len(line) == 90
    assert len(trace_skeleton(skel, spur_px=5, min_pixels=91)) == 0


def test_isolated_pixels_and_empty_masks():
    mask = np.zeros((10, 10), np.uint8)
    assert trace_skeleton(thin(mask)) == []
    mask[5, 5] = 1
    assert trace_skeleton(mask) == []
    assert [p.tolist() for p in trace_skeleton(mask, min_pixels=1)] == [[[5, 5]]]


def test_polylines_are_in_ego_metres():
    # 12 x 6 m at 0.1 m: a horizontal line in row 40 (y = 40.5 * 0.1 - 3 = 1.05 m, left of the ego)
    mask = draw((60, 120), [[(10, 40), (100, 40)]], thickness=3)
    (line,) = mask_to_polylines(mask, range_m=(12, 6), resolution=0.1)
    np.testing.assert_allclose(line[:, 1], 1.05)
    assert line[:, 0].min() == pytest.approx((11 + 0.5) * 0.1 - 6, abs=0.21)
    assert line[:, 0].max() == pytest.approx((99 + 0.5) * 0.1 - 6, abs=0.21)
    assert mask_to_polylines(mask, range_m=(12, 6))[0] == pytest.approx(line)  # resolution inferred


def test_touching_instances_stay_separate():
    ids = np.zeros((40, 100), np.int32)
    ids[18:22, 5:50] = 1
    ids[18:22, 50:95] = 2  # touches instance 1 end to end
    ids[30:33, 10:12] = 3  # tiny blob: still one instance
    out = instance_mask_to_polylines(ids, range_m=(100, 40), resolution=1.0)
    assert sorted(out) == [1, 2, 3]
    assert all(len(parts) == 1 for parts in out.values())
    assert out[1][0][:, 0].max() < out[2][0][:, 0].min()
    blob = out[3][0]  # too small to trace: its skeleton pixels, inside the blob (ego x -39.5..-38.5, y 10.5..12.5)
    assert len(blob) >= 1
    assert (blob[:, 0] >= -39.5).all() and (blob[:, 0] <= -38.5).all()
    assert (blob[:, 1] >= 10.5).all() and (blob[:, 1] <= 12.5).all()


def test_thin_rejects_non_2d():
    with pytest.raises(ShapeMismatchError) as exc:
        thin(np.zeros((2, 3, 4)))
    assert "2-D" in one_line_message(exc)
