"""Vectorised Chamfer AP (sdprior.metrics.ap): resampling, Chamfer distance, matching, AP, inputs."""

from __future__ import annotations

import glob
import math
import pickle

import cv2
import numpy as np
import pytest
from conftest import AV2_LOG, FakeTensor, one_line_message
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from metrics_helpers import instance_input, regression_input, synthetic_rasters

from sdprior.errors import ConfigError, ShapeMismatchError
from sdprior.geometry import resample_by_step
from sdprior.metrics import APAccumulator, average_precision, chamfer_matrix
from sdprior.metrics.ap import ap_from_curve, match_greedy, precision_recall


def line(x0, y0, x1, y1, n=2):
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=1)


def vec(divider=(), ped=(), boundary=()):
    """One sample of vectors: class lists in channel order."""
    return [list(divider), list(ped), list(boundary)]


# -- building blocks -----------------------------------------------------------------------------------
def test_polylines_are_resampled_every_step_plus_their_end():
    # the resampling AP matches on (sdprior.geometry.resample_by_step)
    pts = resample_by_step([[0, 0], [1, 0], [1, 0], [1, 1.1]], step_m=0.25)
    steps = np.hypot(*np.diff(pts, axis=0).T)
    assert pts[0].tolist() == [0, 0] and pts[-1].tolist() == pytest.approx([1, 1.1])
    np.testing.assert_allclose(steps[:-1], 0.25)
    assert 0 < steps[-1] <= 0.25
    assert resample_by_step([[3, 4]], 0.25).tolist() == [[3, 4]]
    assert resample_by_step([[3, 4], [3, 4]], 0.25).tolist() == [[3, 4]]
    # an AP step of 1 m: a 10 m prediction matches its 10 m ground truth exactly, 11 points each
    acc = APAccumulator(step_m=1.0)
    acc.update([[[line(0, 0, 10, 0)], [], []]], [[[line(0, 0, 10, 0)], [], []]])
    assert acc.compute().ap[0].tolist() == [1.0, 1.0, 1.0]
    assert acc._points([line(0, 0, 10, 0)]).shape == (11, 2)


def test_chamfer_hand_made_values():
    a = np.array([[0.0, 0.0], [2.0, 0.0]])
    b = np.array([[0.0, 0.0]])
    c = np.array([[3.0, 4.0]])
    cd = chamfer_matrix([a, b], [b, c])
    # a->b: (0 + 2)/2 = 1, b->a: 0  => 0.5 ; b vs c: 5 ; a->c: (5 + sqrt(17))/2, c->a: sqrt(17)
    np.testing.assert_allclose(cd, [[0.5, ((5 + math.sqrt(17)) / 2 + math.sqrt(17)) / 2], [0.0, 5.0]])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), offset=st.floats(0.0, 3.0))
def test_chamfer_of_parallel_segments_is_their_distance_and_symmetric(seed, offset):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, np.pi)
    u, n = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    base = rng.uniform(-20, 20, 2)
    a = resample_by_step(np.stack([base, base + 10 * u]), 0.25)
    b = a + offset * n
    others = [resample_by_step(rng.uniform(-30, 30, (3, 2)), 0.25) for _ in range(3)]
    cd = chamfer_matrix([a] + others, [b] + others)
    assert cd[0, 0] == pytest.approx(offset, abs=1e-6)
    np.testing.assert_allclose(cd, chamfer_matrix([b] + others, [a] + others).T, atol=1e-9)
    pruned = chamfer_matrix([a] + others, [b] + others, max_distance=2.0)
    close = pruned < np.inf
    np.testing.assert_allclose(pruned[close], cd[close])
    assert (cd[~close] >= 2.0).all()


def test_greedy_matching_by_descending_confidence():
    cd = np.array([[0.2, 0.9], [0.1, 3.0], [2.0, 0.4]])
    # order by confidence: pred 1 (0.9) takes gt 0; pred 0's nearest is gt 0 (taken) -> FP; pred 2 takes gt 1
    assert match_greedy(cd, np.array([0.5, 0.9, 0.1]), 1.0).tolist() == [False, True, True]
    assert match_greedy(cd, np.array([0.9, 0.5, 0.1]), 1.0).tolist() == [True, False, True]
    assert match_greedy(cd, np.array([0.9, 0.5, 0.1]), 0.3).tolist() == [True, False, False]
    assert match_greedy(np.zeros((2, 0)), np.ones(2), 1.0).tolist() == [False, False]


def test_tied_confidences_form_one_operating_point():
    precision, recall = precision_recall(np.array([0.9, 0.5, 0.5, 0.1]), np.array([1, 0, 1, 0], bool), n_gt=4)
    np.testing.assert_allclose(precision, [1.0, 2 / 3, 0.5])
    np.testing.assert_allclose(recall, [0.25, 0.5, 0.5])


def test_ap_interpolations_hand_made():
    precision, recall = np.array([1.0, 0.5, 2 / 3]), np.array([0.5, 0.5, 1.0])
    assert ap_from_curve(precision, recall, "all") == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert ap_from_curve(precision, recall, "10point") == pytest.approx((5 * 1.0 + 5 * 2 / 3) / 10)
    assert ap_from_curve(np.array([1.0]), np.array([0.3]), "10point") == pytest.approx(0.3)  # 0.3 counts as >= 0.3
    with pytest.raises(ConfigError) as exc:
        ap_from_curve(precision, recall, "11point")
    assert "interpolation" in one_line_message(exc)


# -- AP on vectors -------------------------------------------------------------------------------------
def test_ap_is_one_for_ground_truth_against_itself_polylines():
    gt = [
        vec([line(0, 0, 20, 0), line(0, 5, 20, 8)], [line(5, -3, 5, 3)], [line(-30, -10, 40, -10, 5)]),
        vec([line(1, 1, 2, 2)]),
    ]
    result = average_precision(gt, gt)
    np.testing.assert_array_equal(result.ap[:, :], np.ones((3, 3)))
    assert result.map == 1.0 and result.n_gt.tolist() == [3, 1, 1]


@pytest.mark.parametrize(
    "confidences, expected_all, expected_precision, expected_recall",
    [
        ((0.9, 0.5), 1.0, [1.0, 0.5], [1.0, 1.0]),  # match first
        ((0.5, 0.9), 0.5, [0.0, 0.5], [0.0, 1.0]),  # false positive first
        ((0.7, 0.7), 0.5, [0.5], [1.0]),  # tied: one operating point
    ],
)
def test_one_exact_match_and_one_false_positive(confidences, expected_all, expected_precision, expected_recall):
    gt = [vec([line(0, 0, 20, 0)])]
    pred = [vec([line(0, 0, 20, 0), line(0, 10, 20, 10)])]
    scores = [vec(list(confidences))]
    acc = APAccumulator(thresholds_m=(1.0,))
    acc.update(pred, gt, pred_confidence=scores)
    result = acc.compute()
    precision, recall = result.curves[(0, 0)]
    np.testing.assert_allclose(precision, expected_precision)
    np.testing.assert_allclose(recall, expected_recall)
    assert result.ap[0, 0] == pytest.approx(expected_all)
    assert math.isnan(result.ap[1, 0]) and result.map == pytest.approx(expected_all)


def test_shift_of_0_7_m_counts_at_1_0_and_1_5_but_not_0_5():
    gt = [vec(boundary=[line(-20, 2, 30, 2)])]
    pred = [vec(boundary=[line(-20, 2.7, 30, 2.7)])]
    result = average_precision(pred, gt)
    assert result.ap[2].tolist() == [0.0, 1.0, 1.0]
    assert result.to_dict()["ap"]["boundary"] == {"0.5": 0.0, "1": 1.0, "1.5": 1.0}


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n_lines=st.integers(1, 4),
    shifts=st.tuples(st.floats(0.0, 3.0), st.floats(0.0, 3.0)),
)
def test_ap_decreases_monotonically_with_shift(seed, n_lines, shifts):
    s1, s2 = sorted(shifts)
    assume(all(abs(s - t) > 1e-3 for s in shifts for t in (0.5, 1.0, 1.5)))
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi)
    u, n = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    gt_lines = []
    for k in range(n_lines):  # parallel segments 10 m apart, random lengths and along-offsets
        start = 10.0 * k * n + rng.uniform(-5, 5) * u
        gt_lines.append(np.stack([start, start + rng.uniform(5, 40) * u]))
    confidence = [vec(boundary=rng.uniform(0.1, 1.0, n_lines).tolist())]

    def ap(shift):
        pred = [vec(boundary=[g + shift * n for g in gt_lines])]
        return average_precision(pred, [vec(boundary=gt_lines)], pred_confidence=confidence).ap[2]

    a1, a2 = ap(s1), ap(s2)
    assert (a1 >= a2).all()
    np.testing.assert_allclose(a2, [1.0 if s2 < t else 0.0 for t in (0.5, 1.0, 1.5)])


def test_empty_ground_truth_and_empty_predictions():
    gt = [vec([line(0, 0, 10, 0)]), vec()]
    pred = [vec(ped=[line(0, 0, 10, 0)]), vec()]
    result = average_precision(pred, gt)
    assert result.ap[0].tolist() == [0.0, 0.0, 0.0]  # GT, no prediction
    assert np.isnan(result.ap[1]).all()  # predictions but no GT anywhere
    assert np.isnan(result.ap[2]).all()  # nothing at all
    assert result.map == 0.0 and result.n_pred.tolist() == [0, 1, 0]
    nothing = average_precision([vec()], [vec()])
    assert np.isnan(nothing.ap).all() and math.isnan(nothing.map)


def test_vectors_as_class_mappings_and_multi_part_instances():
    parts = [line(0, 0, 10, 0), line(10, 0, 10, 10)]
    gt = [{"divider": [parts]}]
    pred = [{"divider": [np.concatenate(parts)]}]
    assert average_precision(pred, gt).ap[0].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ShapeMismatchError):
        average_precision([{"lanes": []}], gt)
    with pytest.raises(ShapeMismatchError):
        average_precision([[[], []]], gt)
    with pytest.raises(ShapeMismatchError):
        average_precision(pred, gt, pred_confidence=[{"divider": [0.5, 0.5]}])
    with pytest.raises(ShapeMismatchError):
        average_precision(pred + pred, gt)
    for bad in ([], np.zeros((0, 2)), np.zeros((4, 3))):
        with pytest.raises(ShapeMismatchError) as exc:
            average_precision([{"divider": [bad]}], gt)
        one_line_message(exc)


# -- AP on rasters -------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape, range_m", [((100, 200), (60, 30)), ((200, 400), (120, 60)), ((400, 800), (240, 120))])
def test_ap_is_one_for_ground_truth_masks_against_themselves(shape, range_m):
    gt = synthetic_rasters(seed=shape[0], n=3, shape=shape)
    result = average_precision(gt, gt, range_m=range_m)
    np.testing.assert_array_equal(result.ap, np.ones((3, 3)))
    assert (result.n_gt > 0).all()


def test_mask_shift_of_0_7_m():
    # 20 x 10 m at 0.1 m/px (100 x 200): a 7-row lateral shift is 0.7 m
    gt = np.zeros((1, 3, 100, 200), np.uint8)
    cv2.line(gt[0, 2], (20, 40), (180, 40), 1, 5)
    pred = np.roll(gt, 7, axis=2)
    result = average_precision(pred, gt, range_m=(20, 10), resolution=0.1)
    assert result.ap[2].tolist() == [0.0, 1.0, 1.0]
    assert np.isnan(result.ap[:2]).all()


def test_mask_ap_decreases_with_shift():
    gt = synthetic_rasters(seed=7, n=4)
    maps = [average_precision(np.roll(gt, k, axis=2), gt).map for k in (0, 1, 2, 4, 6, 10)]
    assert maps[0] == 1.0 and maps[-1] < 0.5
    assert all(a >= b for a, b in zip(maps, maps[1:]))


def test_confidence_from_probability_scores():
    gt = np.zeros((1, 3, 100, 200), np.uint8)
    cv2.line(gt[0, 0], (20, 30), (180, 30), 1, 5)
    probs = np.zeros((1, 3, 100, 200), np.float32)
    probs[0, 0][gt[0, 0] > 0] = 0.6  # the true line
    fp = np.zeros((100, 200), np.uint8)
    cv2.line(fp, (20, 70), (180, 70), 1, 5)
    probs[0, 0][fp > 0] = 0.9  # a more confident false positive
    kwargs = dict(range_m=(20, 10), thresholds_m=(1.0,))
    assert average_precision(probs, gt, **kwargs).ap[0, 0] == pytest.approx(0.5)
    probs[0, 0][fp > 0] = 0.55  # less confident than the true line
    assert average_precision(probs, gt, **kwargs).ap[0, 0] == pytest.approx(1.0)
    # the same as (N, 4, H, W) logits: background channel first
    logits = np.concatenate(
        [np.full((1, 1, 100, 200), 0.0, np.float32), np.log(probs + 1e-6) - np.log(1 - probs + 1e-6)], axis=1
    )
    assert average_precision(logits, gt, **kwargs).ap[0, 0] == pytest.approx(1.0)
    assert average_precision(FakeTensor(probs), FakeTensor(gt), **kwargs).ap[0, 0] == pytest.approx(1.0)


def test_instance_id_masks_with_confidence_table():
    gt = np.zeros((1, 3, 100, 200), np.int32)
    cv2.line(gt[0, 2], (20, 30), (180, 30), 1, 5)
    cv2.line(gt[0, 2], (100, 30), (100, 90), 2, 5)  # touches instance 1: a T made of two instances
    result = average_precision(gt, gt, range_m=(20, 10), pred_instance_ids=True, gt_instance_ids=True)
    assert result.n_gt[2] == 2 and result.ap[2].tolist() == [1.0, 1.0, 1.0]
    pred = gt.copy()
    cv2.line(pred[0, 2], (20, 80), (60, 80), 3, 5)  # a false positive, instance 3
    table = np.array([[0.0, 0.2, 0.3, 0.9]])  # (N, K): confidence of instance id k
    kwargs = dict(range_m=(20, 10), thresholds_m=(1.0,), pred_instance_ids=True, gt_instance_ids=True)
    low = average_precision(pred, gt, pred_confidence=table, **kwargs).ap[2, 0]
    high = average_precision(pred, gt, pred_confidence=np.array([[0.0, 0.9, 0.8, 0.1]]), **kwargs).ap[2, 0]
    assert high == pytest.approx(1.0) and low == pytest.approx(2 / 3)
    with pytest.raises(ShapeMismatchError):
        average_precision(pred, gt, pred_confidence=np.ones((1, 2)), **kwargs)
    with pytest.raises(ConfigError) as exc:
        average_precision(pred, gt, pred_confidence=np.array([[0.0, np.nan, 1.0, 1.0]]), **kwargs)
    assert "pred_confidence" in one_line_message(exc)
    with pytest.raises(ConfigError) as exc:  # plain masks take no confidence table
        average_precision(pred != 0, gt, pred_confidence=table, range_m=(20, 10))
    assert "pred_confidence" in one_line_message(exc)


def test_raster_predictions_against_vector_ground_truth():
    gt = np.zeros((1, 3, 100, 200), np.uint8)
    cv2.line(gt[0, 1], (20, 50), (180, 50), 1, 5)
    # row 50 -> y = 50.5 * 0.1 - 5 = 0.05 m; columns 20..180 -> x = -7.95 .. 8.05 m
    vectors = [vec(ped=[line(-7.95, 0.05, 8.05, 0.05)])]
    assert average_precision(gt, vectors, range_m=(20, 10)).ap[1].tolist() == [1.0, 1.0, 1.0]


def test_accumulating_batches_equals_one_shot():
    gt = synthetic_rasters(seed=3, n=6)
    pred = np.roll(gt, 2, axis=2)
    whole = average_precision(pred, gt)
    acc = APAccumulator()
    for start in (0, 2, 5):
        stop = {0: 2, 2: 5, 5: 6}[start]
        acc.update(pred[start:stop], gt[start:stop])
    np.testing.assert_array_equal(acc.compute().ap, whole.ap)
    assert acc.samples == 6


def test_shape_and_channel_errors_are_one_line():
    gt = np.zeros((2, 3, 100, 200), np.uint8)
    with pytest.raises(ShapeMismatchError) as exc:
        average_precision(np.zeros((2, 3, 100, 100), np.uint8), gt, range_m=(20, 10))
    assert "differ" in one_line_message(exc)
    with pytest.raises(ShapeMismatchError) as exc:
        average_precision(np.zeros((1, 3, 100, 200), np.uint8), gt, range_m=(20, 10))
    one_line_message(exc)
    with pytest.raises(ShapeMismatchError) as exc:
        average_precision(np.zeros((2, 2, 100, 200)), gt, range_m=(20, 10))
    assert "channels" in one_line_message(exc)
    with pytest.raises(ShapeMismatchError) as exc:
        average_precision(gt, gt, range_m=(20, 10), resolution=0.3)
    one_line_message(exc)
    with pytest.raises(ShapeMismatchError) as exc:
        average_precision([vec()] * 2, np.zeros((2, 4, 100, 200), np.uint8), range_m=(20, 10))
    one_line_message(exc)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(thresholds_m=()), "thresholds_m"),
        (dict(thresholds_m=(0.5, -1)), "thresholds_m"),
        (dict(thresholds_m=("a",)), "thresholds_m"),
        (dict(step_m=0), "step_m"),
        (dict(interpolation="x"), "interpolation"),
        (dict(threshold=float("inf")), "threshold"),
        (dict(range_m=(0, 60)), "range_m"),
        (dict(resolution=-0.3), "resolution"),
        (dict(spur_px=-1), "spur_px"),
    ],
)
def test_bad_configuration_names_the_parameter(kwargs, name):
    with pytest.raises(ConfigError) as exc:
        APAccumulator(**kwargs)
    assert name in one_line_message(exc)


# -- today's figures, reset, merge ---------------------------------------------------------------------
# Obtained with sdprior 0.1 (commit cb4e33a, before the EgoGrid / merge refactor) by running
# APAccumulator((60, 30), 0.3, interpolation=...).update(*regression_input()) and, for the instance ids,
# APAccumulator((60, 30)).update(pred, gt, pred_confidence=table, pred_instance_ids=True,
# gt_instance_ids=True) on instance_input(); values printed with repr().
PINNED_AP = {
    "all": [
        [0.6464646464646465, 0.8181818181818181, 0.8181818181818181],
        [0.6000000000000001, 0.9375, 0.9375],
        [0.5005228758169934, 0.762962962962963, 0.762962962962963],
    ],
    "10point": [
        [0.5818181818181818, 0.8181818181818181, 0.8181818181818181],
        [0.6, 0.9375, 0.9375],
        [0.476078431372549, 0.7333333333333333, 0.7333333333333333],
    ],
}
PINNED_MAP = {"all": 0.7538085649523557, "10point": 0.7373252129134482}
PINNED_COUNTS = {"n_gt": [9, 15, 15], "n_pred": [12, 16, 18]}
PINNED_INSTANCE_AP = [
    [0.125, 0.6875, 0.6875],
    [0.16666666666666666, 0.6666666666666666, 1.0],
    [0.42857142857142855, 0.8163265306122448, 0.8163265306122448],
]


@pytest.mark.parametrize("interpolation", ["all", "10point"])
def test_figures_are_those_of_sdprior_0_1(interpolation):
    scores, gt = regression_input()
    acc = APAccumulator((60, 30), 0.3, interpolation=interpolation)
    acc.update(scores, gt)
    result = acc.compute()
    assert result.n_gt.tolist() == PINNED_COUNTS["n_gt"] and result.n_pred.tolist() == PINNED_COUNTS["n_pred"]
    assert result.ap.tolist() == PINNED_AP[interpolation]
    assert result.map == PINNED_MAP[interpolation]


def test_instance_id_figures_are_those_of_sdprior_0_1():
    pred, gt, table = instance_input()
    acc = APAccumulator((60, 30))
    acc.update(pred, gt, pred_confidence=table, pred_instance_ids=True, gt_instance_ids=True)
    result = acc.compute()
    assert result.ap.tolist() == PINNED_INSTANCE_AP
    assert result.n_gt.tolist() == [4, 6, 7] and result.n_pred.tolist() == [4, 6, 7]


def assert_same_figures(a: APAccumulator, b: APAccumulator) -> None:
    ra, rb = a.compute(), b.compute()
    np.testing.assert_array_equal(ra.ap, rb.ap)
    np.testing.assert_array_equal(ra.n_gt, rb.n_gt)
    np.testing.assert_array_equal(ra.n_pred, rb.n_pred)
    assert ra.curves.keys() == rb.curves.keys()
    for key in ra.curves:
        for x, y in zip(ra.curves[key], rb.curves[key]):
            np.testing.assert_array_equal(x, y)
    assert a.samples == b.samples


@pytest.mark.parametrize("split", [1, 3])
@pytest.mark.parametrize("interpolation", ["all", "10point"])
def test_merging_disjoint_accumulators_equals_one_accumulator(split, interpolation):
    """Float scores give every predicted line its own confidence: merging must rank them across the split."""
    scores, gt = regression_input()
    whole = APAccumulator((60, 30), interpolation=interpolation)
    whole.update(scores, gt)
    conf = np.concatenate(whole._conf[0])
    assert np.unique(conf).size == conf.size > 1  # ranked confidences, not ties
    first = APAccumulator((60, 30), interpolation=interpolation)
    second = APAccumulator((60, 30), interpolation=interpolation)
    first.update(scores[:split], gt[:split])
    second.update(FakeTensor(scores[split:]), gt[split:])
    # the second half's lines are ranked among the first half's: neither half alone gives the figures
    assert not np.array_equal(first.compute().ap, whole.compute().ap)
    # as after torch.distributed.all_gather_object: the state travels pickled; merge in either order
    for a, b in ((first, second), (second, first)):
        merged = pickle.loads(pickle.dumps(a)).merge(pickle.loads(pickle.dumps(b)))
        assert_same_figures(merged, whole)
        assert merged.compute().map == PINNED_MAP[interpolation]


def test_merging_vector_accumulators_with_confidences_across_the_split():
    gt = [vec([line(0, 0, 20, 0)]), vec([line(0, 5, 20, 5)])]
    pred = [vec([line(0, 0, 20, 0), line(0, 10, 20, 10)]), vec([line(0, 5.2, 20, 5.2)])]
    conf = [vec([0.4, 0.9]), vec([0.6])]  # the first sample's false positive outranks both hits
    whole = APAccumulator(thresholds_m=(1.0,))
    whole.update(pred, gt, pred_confidence=conf)
    first, second = APAccumulator(thresholds_m=(1.0,)), APAccumulator(thresholds_m=(1.0,))
    first.update(pred[:1], gt[:1], pred_confidence=conf[:1])
    second.update(pred[1:], gt[1:], pred_confidence=conf[1:])
    assert first.compute().ap[0, 0] == pytest.approx(0.5)  # alone: 0.9 FP, 0.4 TP of 1
    assert_same_figures(first.merge(second), whole)
    # ranked 0.9 FP, 0.6 TP (precision 1/2, recall 1/2), 0.4 TP (2/3, 1): envelope 2/3 at both recalls
    assert whole.compute().ap[0, 0] == pytest.approx(2 / 3)


def test_merge_with_an_empty_accumulator_and_reset():
    scores, gt = regression_input()
    reference = APAccumulator((60, 30))
    reference.update(scores, gt)
    full = APAccumulator((60, 30))
    full.update(scores, gt)
    assert_same_figures(full.merge(APAccumulator((60, 30))), reference)  # full + empty
    merged = APAccumulator((60, 30)).merge(full)  # empty + full
    assert_same_figures(merged, reference)
    full.update(scores, gt)  # the merged accumulator does not share full's lists
    assert_same_figures(merged, reference)
    full.reset()
    assert full.samples == 0 and np.isnan(full.compute().ap).all() and full.compute().n_pred.sum() == 0
    full.update(scores, gt)
    assert_same_figures(full, reference)


@pytest.mark.parametrize(
    "kwargs",
    [dict(thresholds_m=(0.5, 1.0)), dict(step_m=0.5), dict(interpolation="10point"), dict(range_m=(120, 60))],
)
def test_merge_refuses_other_configurations(kwargs):
    other = APAccumulator(**{"range_m": (60, 30), **kwargs})
    with pytest.raises(ConfigError) as exc:
        APAccumulator((60, 30)).merge(other)
    assert "configuration" in one_line_message(exc)
    with pytest.raises(ConfigError):
        APAccumulator().merge("not an accumulator")


# -- real data: Argoverse 2 Pittsburgh log (fixtures/av2) ---------------------------------------------
@pytest.fixture(scope="module")
def av2_gt():
    hdmap_module = pytest.importorskip("sdprior.hdmap")
    hd = pytest.importorskip("sdprior.raster.hd")
    import pandas as pd

    poses_file = glob.glob(str(AV2_LOG / "city_SE3_egovehicle.feather"))[0]
    df = pd.read_feather(poses_file).iloc[::400]
    qw, qx, qy, qz = (df[c].to_numpy() for c in ("qw", "qx", "qy", "qz"))
    yaw = np.degrees(np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2)))
    poses = np.stack([df["tx_m"].to_numpy(), df["ty_m"].to_numpy(), yaw], axis=1)
    hdmap = hdmap_module.load_hdmap(AV2_LOG)
    out = hd.rasterize_hdmap(hdmap, poses, instances=True)
    return out.semantic, out.instances


def test_real_av2_ground_truth_against_itself_and_shifted(av2_gt):
    semantic, instances = av2_gt
    assert (semantic.sum(axis=(0, 2, 3)) > 0).all()
    assert average_precision(semantic, semantic).map == 1.0
    assert average_precision(instances, instances, pred_instance_ids=True, gt_instance_ids=True).map == 1.0
    maps = [average_precision(np.roll(semantic, k, axis=2), semantic).ap.mean(axis=0) for k in (0, 2, 4)]
    assert (maps[0] >= maps[1]).all() and (maps[1] >= maps[2]).all() and maps[2][0] < 0.5
