"""MapTR's vector AP (``--protocol maptr``) on hand-worked cases (shared/VECTOR_AP_NOTES.md) and invariances."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from vector_helpers import ap, as_pred, frames, nuscenes_gt, seg

from sdprior.metrics.vector_eval import VectorEvalWarning, evaluate_vectors
from sdprior.metrics.vector_eval.inputs import lines_from_arrays
from sdprior.metrics.vector_eval.maptr import resample_fixed

GT1 = {"a": [("divider", seg(-20, 20))]}
GT2 = {"a": [("divider", seg(-20, 20)), ("divider", seg(-20, 20, -10.0))]}


def test_resampling_is_linspace_and_interpolate():
    line = np.array([[0, 0], [1, 0], [1, 0], [3, 2], [-4, 5]], dtype=float)
    pts = resample_fixed(lines_from_arrays([line], [0], [0], [np.nan], [0]))[0]
    ls = shapely.linestrings(line)
    ref = np.array([shapely.get_coordinates(ls.interpolate(d))[0] for d in np.linspace(0, ls.length, 100)])
    np.testing.assert_allclose(pts, ref, atol=1e-12)
    assert pts.shape == (100, 2) and (pts[0] == line[0]).all() and (pts[-1] == line[-1]).all()


@pytest.mark.parametrize("shift, expected", [(0.3, [1, 1, 1]), (0.7, [0, 1, 1]), (1.2, [0, 0, 1]), (1.7, [0, 0, 0])])
def test_a_parallel_shift_crosses_each_threshold(shift, expected):
    # a parallel line at distance d: Chamfer d (each of the 100 points is d from the other line's points)
    result = ap({"a": [("divider", seg(-20, 20, shift), 0.5)]}, GT1, "maptr")
    assert [result[k] for k in ("0.5", "1.0", "1.5")] == expected


def test_threshold_is_inclusive():
    assert ap({"a": [("divider", seg(-20, 20, 0.5), 0.5)]}, GT1, "maptr")["0.5"] == 1.0


def test_flat_caps_pre_filter():
    # Chamfer 1.0 m, but the 2 m flat-capped buffers of x in [0, 1] and [1.5, 2.5] do not meet: FP everywhere
    gt = {"a": [("divider", seg(0, 1))]}
    assert ap({"a": [("divider", seg(1.5, 2.5), 0.9)]}, gt, "maptr") == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}
    # the same pair 0.5 m closer overlaps (flat caps at 1 and 1.0 touch): TP at 1.0 m (Chamfer 0.5)
    assert ap({"a": [("divider", seg(1.0, 2.0), 0.9)]}, gt, "maptr")["1.0"] == 1.0


def test_a_zero_length_prediction_has_an_empty_buffer():
    # two equal points: Chamfer 0.25 m to a GT crossing it, but its buffer is empty, so it is never scored
    gt = {"a": [("divider", [[0.0, -1.0], [0.0, 1.0]])]}
    assert ap({"a": [("divider", [[0.0, 0.0], [0.0, 0.0]], 0.9)]}, gt, "maptr")["1.5"] == 0.0
    assert ap({"a": [("divider", [[0.0, -0.01], [0.0, 0.01]], 0.9)]}, gt, "maptr")["1.5"] == 1.0


def test_confidence_order_descending():
    tp_high = {"a": [("divider", seg(-20, 20), 0.9), ("divider", seg(-20, 20, 8.0), 0.1)]}
    tp_low = {"a": [("divider", seg(-20, 20), 0.1), ("divider", seg(-20, 20, 8.0), 0.9)]}
    assert ap(tp_high, GT2, "maptr")["0.5"] == 0.5
    assert ap(tp_low, GT2, "maptr")["0.5"] == 0.25


def test_no_fallback_to_the_second_best_gt():
    # two preds whose best GT is the same: the second is FP even though the other GT is within 1.5 m
    gt = {"a": [("divider", seg(-20, 20)), ("divider", seg(-20, 20, 1.2))]}
    pred = {"a": [("divider", seg(-20, 20, 0.1), 0.9), ("divider", seg(-20, 20, 0.2), 0.8)]}
    assert ap(pred, gt, "maptr")["1.5"] == 0.5


def test_predictions_are_not_clipped():
    # a pred running 30 m beyond the patch end: half its 100 points lie 0-30 m past the GT's end
    gt = {"a": [("divider", seg(0, 60))]}  # cut to x <= 30
    result = ap({"a": [("divider", seg(0, 60), 0.9)]}, gt, "maptr")
    assert result == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}  # Chamfer ~3.8 m
    assert ap({"a": [("divider", seg(0, 30), 0.9)]}, gt, "maptr")["0.5"] == 1.0


def test_empty_frames_and_false_positive_only_frames():
    # a frame with only FPs lowers precision (dataset-wide ranking); an empty frame changes nothing
    gt = {"a": [("divider", seg(-20, 20))], "b": [], "c": []}
    pred = {"a": [("divider", seg(-20, 20), 0.5)], "b": [("divider", seg(-20, 20), 0.9)], "c": []}
    assert ap(pred, gt, "maptr")["0.5"] == 0.5
    p, g = frames({"a": []}, {"a": [], "b": []})
    with pytest.warns(VectorEvalWarning, match="PRED covers 1 of GT's 2 samples"):
        result = evaluate_vectors(p, g, "maptr")
    assert result["map"] == 0.0 and result["samples"] == 2


def test_gt_as_pred_scores_one_and_classes_without_gt_count_zero():
    gt = nuscenes_gt(30)
    result = evaluate_vectors(as_pred(gt), gt, "maptr")
    assert result["map"] == 1.0
    assert set(result) >= {"protocol", "ap", "map", "samples", "counts"}
    assert list(result["ap"]) == ["divider", "ped_crossing", "boundary"]
    no_crossing = gt[gt["class"] != "ped_crossing"]
    result = evaluate_vectors(as_pred(no_crossing), no_crossing, "maptr")
    assert result["ap"]["ped_crossing"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}
    assert result["map"] == pytest.approx(2 / 3)


def test_invariant_to_row_order_and_sample_names():
    gt = nuscenes_gt(20)
    pred = as_pred(gt, seed=3)
    # a realistic prediction: every element moved by a seeded offset of up to 1 m, a tenth dropped
    rng = np.random.default_rng(1)
    pred["geometry"] = shapely.transform(pred.geometry.array, lambda xy: xy + rng.normal(0, 0.4, xy.shape))
    pred = pred.iloc[rng.permutation(len(pred))[: int(0.9 * len(pred))]]
    base = evaluate_vectors(pred, gt, "maptr")
    assert 0.1 < base["map"] < 0.95
    shuffled = pred.iloc[np.random.default_rng(2).permutation(len(pred))]
    assert evaluate_vectors(shuffled, gt, "maptr")["ap"] == base["ap"]
    renamed_gt, renamed_pred = gt.copy(), pred.copy()
    names = {s: f"x{i}" for i, s in enumerate(gt.attrs["sdprior_vectors"]["sample_ids"])}
    for frame in (renamed_gt, renamed_pred):
        frame["sample_id"] = frame["sample_id"].map(names)
        frame.attrs["sdprior_vectors"]["sample_ids"] = list(names.values())
    assert evaluate_vectors(renamed_pred, renamed_gt, "maptr")["ap"] == base["ap"]


def test_range_cuts_the_gt():
    gt = {"a": [("divider", seg(-50, 50))]}
    pred = {"a": [("divider", seg(-30, 30), 0.9)]}
    assert ap(pred, gt, "maptr")["0.5"] == 1.0
    assert ap(pred, gt, "maptr", range_m=(100, 30))["0.5"] == 0.0
