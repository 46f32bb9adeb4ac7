"""P-MapNet's vector AP (``pmapnet``: its code's steps, bugs included) and ``pmapnet-fixed``, on the
hand-worked cases of shared/VECTOR_AP_NOTES.md."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from vector_helpers import ap, as_pred, av2_gt, frames, nuscenes_gt, seg

from sdprior.errors import ConfigError, InputFileError
from sdprior.metrics.vector_eval import evaluate_vectors
from sdprior.metrics.vector_eval.inputs import lines_from_arrays
from sdprior.metrics.vector_eval.pmapnet import SAMPLED_RECALLS, canvas_shape, resample_step

GT1 = {"a": [("divider", seg(-20, 20))]}
GT2 = {"a": [("divider", seg(-20, 20)), ("divider", seg(-20, 20, -10.0))]}
ALL = ("0.5", "1.0", "1.5")


def _same(result: dict, value: float) -> bool:
    return all(result[k] == pytest.approx(value, abs=1e-6) for k in ALL)


def test_sampled_recalls_are_torch_float32_linspace():
    assert SAMPLED_RECALLS.dtype == np.float32
    assert SAMPLED_RECALLS[6] == np.float32(0.70000005)
    assert SAMPLED_RECALLS[6] > np.float32(0.7)
    # the values torch.linspace(0.1, 1, 10) gives (read from torch 2.x when this was written)
    assert SAMPLED_RECALLS.tolist() == pytest.approx([0.1 * k for k in range(1, 11)], abs=1e-7)


def test_canvas_and_gt_resampling():
    assert canvas_shape((60, 30), 0.15) == (200, 400)
    assert canvas_shape((120, 60), 0.3) == (200, 400)
    lines = lines_from_arrays(
        [np.array([[0.0, 0.0], [3.5, 0.0]]), np.array([[0.0, 0.0], [0.8, 0.0]])], [0, 0], [0, 0], [np.nan] * 2, [0, 1]
    )
    out = resample_step(lines, 1.0)
    assert len(out) == 1  # the 0.8 m part is one point: it vanishes
    np.testing.assert_allclose(
        out.line(0), [[0, 0], [1, 0], [2, 0], [3, 0]]
    )  # np.arange(0, 3.5, 1): the last 0.5 m goes


def test_ascending_confidence_order():
    tp_high = {"a": [("divider", seg(-20, 20), 0.9), ("divider", seg(-20, 20, 8.0), 0.1)]}
    tp_low = {"a": [("divider", seg(-20, 20), 0.1), ("divider", seg(-20, 20, 8.0), 0.9)]}
    assert _same(ap(tp_high, GT2, "pmapnet"), 0.25)  # MapTR: 0.5
    assert _same(ap(tp_low, GT2, "pmapnet"), 0.5)  # MapTR: 0.25
    assert _same(ap(tp_high, GT2, "pmapnet-fixed"), 0.5)  # descending, as it should be
    assert _same(ap(tp_low, GT2, "pmapnet-fixed"), 0.25)


def test_a_split_line_shifts_every_later_confidence():
    # the first FP leaves the patch and comes back: 2 ids, 1 confidence; the TP (0.1) takes the FP's 0.5
    split = [[-25, 5], [-10, 5], [-10, 20], [10, 20], [10, 5], [25, 5]]
    rows = [("divider", split, 0.9), ("divider", seg(-20, 20), 0.1), ("divider", seg(-20, 20, -8.0), 0.5)]
    assert _same(ap({"a": rows}, GT1, "pmapnet"), 1 / 3)
    unsplit = [("divider", [[-25, 5], [25, 5]], 0.9), *rows[1:]]
    assert _same(ap({"a": unsplit}, GT1, "pmapnet"), 1.0)
    assert _same(ap({"a": rows}, GT1, "pmapnet-fixed"), 0.25)  # TP last of 4 (the split FP is 2 instances)


def test_recall_of_seven_tenths_misses_the_float32_sample():
    ys = np.arange(-13.5, 14, 3.0)
    gt = {"a": [("divider", seg(-20, 20, y)) for y in ys]}
    pred = {"a": [("divider", seg(-20, 20, y), 0.9) for y in ys[:7]]}
    assert _same(ap(pred, gt, "pmapnet"), 0.6)  # 0.70000005 > 7/10: the 7th sample finds no recall
    assert _same(ap(pred, gt, "pmapnet-fixed"), 0.7)
    assert _same(ap(pred, gt, "maptr"), 0.7)


def test_a_short_fragment_removes_its_gt():
    # CD(fragment -> GT) = 0 but IoU < 0.1: no match, yet the GT's column is blanked
    pred = {"a": [("divider", seg(0, 3), 0.1), ("divider", seg(-20, 20, 0.15), 0.9)]}
    assert _same(ap(pred, GT1, "pmapnet"), 0.0)
    assert _same(ap(pred, GT1, "pmapnet-fixed"), 1.0)
    assert _same(ap(pred, GT1, "maptr"), 1.0)


def test_one_metre_offset_never_matches_at_fine_resolution():
    pred = {"a": [("divider", seg(-20, 20, 1.0), 0.9)]}
    assert _same(ap(pred, GT1, "pmapnet"), 0.0)  # 5 px at 0.15 m = 0.75 m wide: no pixel overlap, IoU 0
    assert ap(pred, GT1, "maptr") == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}


@pytest.mark.parametrize("shift, expected", [(0.0, 1.0), (0.3, 1.0), (0.75, 1.0), (1.0, 0.0), (1.2, 0.0)])
def test_a_parallel_shift_matches_while_the_pixels_overlap(shift, expected):
    # 5 px rows at 0.15 m: a 0.75 m shift (5 px after truncation, rows 102-106 against 98-102) still shares
    # one row: IoU 1/9 >= 0.1 and a one-directional CD of 2 px = 0.3 m, TP at every threshold; from 1 m on
    # no pixel is shared: IoU 0, and even a CD of 1.2 m < 1.5 m is no match (its GT is blanked)
    assert _same(ap({"a": [("divider", seg(-20, 20, shift), 0.9)]}, GT1, "pmapnet"), expected)


def test_empty_and_false_positive_only_frames():
    # P-MapNet averages per frame: an FP-only frame scores 0 (recall 0/0), an empty frame is skipped
    gt = {"a": [("divider", seg(-20, 20))], "b": [], "c": []}
    pred = {"a": [("divider", seg(-20, 20), 0.5)], "b": [("divider", seg(-20, 20), 0.9)], "c": []}
    assert _same(ap(pred, gt, "pmapnet"), 0.5)
    p, g = frames(pred, gt)
    result = evaluate_vectors(p, g, "pmapnet")
    assert result["ap"]["boundary"] == {k: None for k in ALL}  # no instance of the class anywhere: NaN
    assert result["map"] == pytest.approx(0.5)


def test_gt_as_pred_is_pinned_below_one():
    # GT's 1 m resampling drops the last < 1 m of every GT line and its < 1 m pieces, so the predictions
    # (the full lines) hold instances GT lacks (FP) and reach a little past GT's ends; with the (seeded random)
    # scores ascending, the FPs cost precision: 0.99413 on 25 samples of the nuScenes fixture. MapTR: exactly 1.
    gt = nuscenes_gt(25)
    result = evaluate_vectors(as_pred(gt), gt, "pmapnet")
    assert result["map"] == pytest.approx(0.994129, abs=1e-5)
    fixed = evaluate_vectors(as_pred(gt), gt, "pmapnet-fixed")
    assert fixed["map"] == 1.0
    assert result["counts"]["divider"]["gt"] < fixed["counts"]["divider"]["gt"]


def test_invariant_to_frame_order_and_sample_names():
    gt = av2_gt(12, 200)
    pred = as_pred(gt, seed=5)
    rng = np.random.default_rng(0)
    import shapely

    pred["geometry"] = shapely.transform(pred.geometry.array, lambda xy: xy + rng.normal(0, 0.2, xy.shape))
    base = evaluate_vectors(pred, gt, "pmapnet")
    assert 0.2 < base["map"] < 0.99
    ids = gt.attrs["sdprior_vectors"]["sample_ids"]
    # whole frames in another order (rows keep their order inside a frame: P-MapNet's ids depend on it)
    order = {s: k for k, s in enumerate(ids[::-1])}
    moved = pred.iloc[np.argsort([order[s] for s in pred["sample_id"]], kind="stable")]
    gt_moved = gt.copy()
    gt_moved.attrs["sdprior_vectors"] = {**gt.attrs["sdprior_vectors"], "sample_ids": ids[::-1]}
    again = evaluate_vectors(moved, gt_moved, "pmapnet")
    for cls, values in base["ap"].items():
        assert again["ap"][cls] == pytest.approx(values, abs=1e-6)  # float32 sums in another order


def test_uint8_ids_saturate():
    # 300 short parallel lines in one frame: ids 255.. merge into one instance under pmapnet, not under -fixed
    lines = [("divider", seg(-29, -28 + (k % 50), -14.5 + 0.6 * (k // 6)), 0.5) for k in range(300)]
    p, g = frames({"a": lines[:40]}, {"a": [(c, pts) for c, pts, _ in lines]})
    faithful = evaluate_vectors(p, g, "pmapnet")["counts"]["divider"]["gt"]
    fixed = evaluate_vectors(p, g, "pmapnet-fixed")["counts"]["divider"]["gt"]
    assert faithful <= 255 < fixed


def test_bad_arguments():
    p, g = frames({"a": []}, GT1)
    with pytest.raises(ConfigError, match="protocol"):
        evaluate_vectors(p, g, "hdmapnet")
    with pytest.raises(ConfigError, match="resolution"):
        evaluate_vectors(p, g, "maptr", resolution=0.15)
    with pytest.raises(ConfigError, match="resolution"):
        evaluate_vectors(p, g, "pmapnet", resolution=-1)
    p, g = frames({"x": [], "y": []}, GT1)
    with pytest.raises(InputFileError, match="2 sample id"):
        evaluate_vectors(p, g, "pmapnet")


def _pmapnet_loop(cd, iou, threshold, gate=0.1):
    """P-MapNet's matching loop (AP.py:70-90) transcribed: global arg-min, blank row and column."""
    work = np.minimum(cd, np.float32(threshold))
    matches = []
    while work.size:
        i, j = divmod(int(np.argmin(work)), work.shape[1])
        if work[i, j] >= np.float32(threshold):
            break
        if iou[i, j] >= np.float32(gate):
            matches.append((i, j))
        work[i, :] = threshold
        work[:, j] = threshold
    return matches


@given(
    st.integers(1, 5),
    st.integers(1, 5),
    st.data(),
)
def test_matching_walk_is_the_argmin_loop(n_pred, n_gt, data):
    from sdprior.metrics.vector_eval.pmapnet import FAITHFUL, match

    values = st.sampled_from([0.0, 0.1, 0.3, 0.3, 0.7, 1.2, 2.0, np.inf])
    cd = np.array(data.draw(st.lists(values, min_size=n_pred * n_gt, max_size=n_pred * n_gt)), np.float32)
    iou = np.array(data.draw(st.lists(st.sampled_from([0.0, 0.05, 0.1, 0.5]), min_size=cd.size, max_size=cd.size)))
    cd, iou = cd.reshape(n_pred, n_gt), iou.astype(np.float32).reshape(n_pred, n_gt)
    for threshold in (0.5, 1.0, 1.5):
        assert match(cd, iou, threshold, FAITHFUL)[0] == _pmapnet_loop(cd, iou, threshold)
