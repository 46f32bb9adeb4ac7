"""The fast P-MapNet protocols (issue 17) give exactly the numbers of the implementation before them
(tests/vector_eval_pmapnet_reference.py), and the shortcuts they take are exact: drawing on row bands of the
canvas, OpenCV's distances rounded back to exact ones, the lower bound that prunes pairs."""

from __future__ import annotations

import importlib.util
import warnings

import cv2
import numpy as np
import pytest
from conftest import REPO
from hypothesis import given, settings
from hypothesis import strategies as st
from vector_eval_pmapnet_reference import evaluate_pmapnet as reference_evaluate

from sdprior.metrics.vector_eval.inputs import lines_from_arrays, prepare
from sdprior.metrics.vector_eval.pmapnet import FAITHFUL, FIXED, evaluate_pmapnet
from sdprior.metrics.vector_eval.pmapnet_chamfer import _exact_values, _lower_bound_sums
from sdprior.metrics.vector_eval.pmapnet_raster import InstanceTable, draw_overwriting, draw_separately, part_boxes

THRESHOLDS = (0.5, 1.0, 1.5)


def _benchmark():
    spec = importlib.util.spec_from_file_location("vector_eval_benchmark", REPO / "benchmarks" / "vector_eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def benchmark_inputs():
    """Every 60th pose of the benchmark's log (a sixth of its set) with its seeded noisy predictions."""
    bench = _benchmark()
    gt = bench.ground_truth(60, 0)
    pred, _ = bench.predictions(gt, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return prepare(pred, gt)


@pytest.mark.parametrize("opts", [FAITHFUL, FIXED], ids=["pmapnet", "pmapnet-fixed"])
def test_same_numbers_as_the_reference_on_the_benchmark_set(benchmark_inputs, opts):
    import vector_eval_pmapnet_reference as ref

    ref_opts = ref.FAITHFUL if opts is FAITHFUL else ref.FIXED
    new = evaluate_pmapnet(benchmark_inputs, (60.0, 30.0), 0.15, THRESHOLDS, opts)
    old = reference_evaluate(benchmark_inputs, (60.0, 30.0), 0.15, THRESHOLDS, ref_opts)
    assert len(benchmark_inputs.sample_ids) == 44
    assert 0.4 < new[1] < 0.8
    assert new == old  # APs, mAP and counts, digit for digit


def test_same_numbers_as_the_reference_at_120_by_60(benchmark_inputs):
    # P-MapNet's long range: 0.3 m pixels, so the threshold is 5 px and other pairs are pruned
    import vector_eval_pmapnet_reference as ref

    new = evaluate_pmapnet(benchmark_inputs, (120.0, 60.0), 0.3, THRESHOLDS, FAITHFUL)
    old = reference_evaluate(benchmark_inputs, (120.0, 60.0), 0.3, THRESHOLDS, ref.FAITHFUL)
    assert new == old


def _full_canvas_instances(pix, parts, idx, shape, thickness, overwrite):
    """Instances drawn the plain way, frame by frame on the whole canvas: {(group, id or part): flat pixels}."""
    out = {}
    for f in range(2):
        in_frame = idx[parts.frame[idx] == f]
        for c in range(3):
            mine = in_frame[parts.label[in_frame] == c]
            if overwrite:
                mask = np.zeros(shape, np.uint8)
                for k in mine:
                    first = 1 + int(np.flatnonzero(in_frame == k)[0])  # ids count on over the frame's classes
                    pts = pix[parts.starts[k] : parts.starts[k] + parts.counts[k]]
                    cv2.polylines(mask, [pts], False, color=min(first, 255), thickness=thickness)
                for v in np.unique(mask[mask > 0]):
                    out[(3 * f + c, int(v))] = np.flatnonzero(mask.reshape(-1) == v)
            else:
                for k in mine:
                    mask = np.zeros(shape, np.uint8)
                    pts = pix[parts.starts[k] : parts.starts[k] + parts.counts[k]]
                    cv2.polylines(mask, [pts], False, color=1, thickness=thickness)
                    if mask.any():
                        out[(3 * f + c, int(k))] = np.flatnonzero(mask.reshape(-1))
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([1, 2, 5, 7]), st.booleans())
def test_band_drawing_is_whole_canvas_drawing(seed, thickness, overwrite):
    # two frames of lines across the canvas, along and off its borders (pixel coordinates 0..W inclusive, as
    # clipped parts give), short ones, overlapping ones
    rng = np.random.default_rng(seed)
    shape = (40, 80)
    arrays = []
    n_lines = int(rng.integers(1, 16))
    for _ in range(n_lines):
        n = int(rng.integers(2, 6))
        centre = rng.uniform([-2, -2], [82, 42])
        pts = centre + rng.normal(0, rng.choice([2.0, 15.0, 40.0]), (n, 2))
        arrays.append(np.clip(pts, [0, 0], [80, 40]))
    frame, labels = rng.integers(0, 2, n_lines), rng.integers(0, 3, n_lines)
    parts = lines_from_arrays(arrays, frame, labels, np.full(n_lines, 0.5), np.arange(n_lines))
    pix = parts.coords.astype(np.int32)
    idx = np.lexsort((parts.row, parts.label, parts.frame))
    boxes = part_boxes(pix, parts)
    expected = _full_canvas_instances(pix, parts, idx, shape, thickness, overwrite)
    if overwrite:
        line_conf = np.tile(np.arange(300, dtype=np.float32), (2, 1))  # the confidence of id k: k
        conf_len = np.array([300, 300])
        group, sizes, conf, pixels = draw_overwriting(
            pix, parts, boxes, idx, parts.frame[idx], 2, 3, line_conf, conf_len, shape, thickness, True
        )
    else:
        conf_of_part = idx.astype(np.float64)  # the confidence of a part: its index
        group, sizes, conf, pixels = draw_separately(
            pix, parts, boxes, idx, parts.frame[idx], 3, conf_of_part, shape, thickness
        )
    keys = [(int(g), int(v)) for g, v in zip(group, conf)]
    got = dict(zip(keys, np.split(pixels, np.cumsum(sizes)[:-1])))
    assert got.keys() == expected.keys()
    assert list(group) == sorted(group)
    for key, flat in expected.items():
        np.testing.assert_array_equal(got[key], flat)  # the same pixels, row-major


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_distances_are_exact_whatever_the_crop(seed):
    # OpenCV's float32 distances differ by an ulp with the pixel's place in the crop; rounded back they are
    # the correctly rounded float32 of the exact distance, on every crop
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(3, 90)), int(rng.integers(3, 90))
    zeros = rng.random((h, w)) < rng.choice([0.002, 0.02, 0.2])
    zeros[rng.integers(h), rng.integers(w)] = True
    yy, xx = np.nonzero(zeros)
    grid_y, grid_x = np.mgrid[:h, :w]
    d2 = ((grid_y[..., None] - yy) ** 2 + (grid_x[..., None] - xx) ** 2).min(axis=-1)
    truth = np.sqrt(d2.astype(np.float64)).astype(np.float32).astype(np.float64)
    for top, left in ((0, 0), (int(rng.integers(0, 5)), int(rng.integers(0, 5)))):
        src = np.ones((h + top, w + left), np.uint8)
        src[top:, left:][zeros] = 0
        v = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[top:, left:]
        for canvas in ((200, 400), (600, 800), (1000, 1000)):  # the float32 and the float64 recovery
            exact, zero = _exact_values(v.reshape(-1), canvas)
            np.testing.assert_array_equal(exact, truth.reshape(-1))
            np.testing.assert_array_equal(zero, d2.reshape(-1) == 0)


def _table(pixel_sets: list[np.ndarray], width: int) -> InstanceTable:
    sizes = np.array([len(p) for p in pixel_sets], np.int64)
    flat = np.concatenate(pixel_sets)
    rows, cols = (flat // width).astype(np.int32), (flat % width).astype(np.int32)
    starts = np.cumsum(sizes) - sizes
    ends = starts + sizes - 1
    boxes = np.column_stack(
        (rows[starts], np.minimum.reduceat(cols, starts), rows[ends], np.maximum.reduceat(cols, starts))
    ).astype(np.int64)
    return InstanceTable(np.zeros(len(sizes), np.int64), starts, sizes, boxes, rows, cols, np.zeros(len(sizes)))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_pruning_bound_never_exceeds_the_distance_sum(seed):
    rng = np.random.default_rng(seed)
    width = 60
    sets = []
    for _ in range(3):
        mask = np.zeros((30, width), np.uint8)
        pts = rng.integers([0, 0], [width, 30], (int(rng.integers(2, 5)), 2)).astype(np.int32)
        cv2.polylines(mask, [pts], False, color=1, thickness=int(rng.choice([1, 3, 5])))
        sets.append(np.flatnonzero(mask.reshape(-1)))
    table = _table(sets, width)
    pi, pj = np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3)
    bound = _lower_bound_sums(table, table, pi, pj)
    for k, (i, j) in enumerate(zip(pi, pj)):
        a = np.column_stack(np.divmod(sets[i], width))
        b = np.column_stack(np.divmod(sets[j], width))
        exact = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).min(axis=1)).sum()
        assert bound[k] <= exact + 1e-9
        if i == j:
            assert bound[k] == 0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_lines_inside_the_box_skip_the_overlay_with_the_same_cut(seed):
    # inside and outside the box, across, along and ending on its border, self-crossing, closed, with
    # repeated points
    from vector_eval_pmapnet_reference import clip_parts as reference_clip

    from sdprior.metrics.vector_eval.inputs import clip_parts

    rng = np.random.default_rng(seed)
    arrays = []
    for _ in range(12):
        n = int(rng.integers(2, 7))
        pts = rng.uniform(-1, 1, 2) * rng.choice([5.0, 14.0, 16.0]) + rng.normal(0, rng.choice([0.5, 4.0]), (n, 2))
        kind = rng.integers(0, 5)
        if kind == 4:  # ending on the border, as GT lines cut to the patch do
            pts[0, int(rng.integers(0, 2))] = rng.choice([-15.0, 15.0])
            pts[-1, int(rng.integers(0, 2))] = rng.choice([-15.0, 15.0])
        if kind == 1:
            pts = np.vstack((pts, pts[:1]))  # closed
        elif kind == 2:
            pts = np.insert(pts, 1, pts[1], axis=0)  # a repeated point
        elif kind == 3:
            pts = np.vstack((pts, [[pts[0, 0], 15.0], [pts[0, 0], 12.0]]))  # touching the border
        arrays.append(pts)
    lines = lines_from_arrays(arrays, np.zeros(12), rng.integers(0, 3, 12), rng.random(12), np.arange(12))
    box = (-15.0, -15.0, 15.0, 15.0)
    got, got_cut = clip_parts(lines, box)
    want, want_cut = reference_clip(lines, box)
    np.testing.assert_array_equal(got_cut, want_cut)
    for field in ("coords", "starts", "counts", "frame", "label", "score", "row"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
