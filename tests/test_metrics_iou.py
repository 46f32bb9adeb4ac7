"""IoU / mIoU / IoU-by-band metrics (sdprior.metrics.iou) and the input rules (sdprior.metrics.inputs)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from conftest import FakeTensor, one_line_message
from hypothesis import given, settings
from hypothesis import strategies as st
from metrics_helpers import regression_input

from sdprior.errors import ConfigError, ShapeMismatchError
from sdprior.grid import EgoGrid
from sdprior.metrics import IoUAccumulator, iou_per_class, to_numpy
from sdprior.metrics.inputs import class_probabilities, pred_masks
from sdprior.metrics.iou import band_columns, parse_bands


def random_masks(rng: np.random.Generator, n: int = 4, h: int = 20, w: int = 40, p: float = 0.2) -> np.ndarray:
    return (rng.random((n, 3, h, w)) < p).astype(np.uint8)


# -- inputs --------------------------------------------------------------------------------------------
def test_to_numpy_uses_detach_cpu_numpy_for_tensors():
    data = np.arange(6).reshape(2, 3)
    tensor = FakeTensor(data)
    assert to_numpy(tensor) is data
    assert tensor.calls == ["detach", "cpu"]
    assert to_numpy([[1, 2]]).shape == (1, 2)


def test_real_torch_tensor_gives_same_iou_as_numpy():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    pred, gt = random_masks(rng), random_masks(rng)
    expected = iou_per_class(pred, gt)
    got = iou_per_class(torch.from_numpy(pred).bool().requires_grad_(False), torch.from_numpy(gt))
    np.testing.assert_allclose(got, expected)
    logits = torch.randn(4, 4, 20, 40, requires_grad=True)
    np.testing.assert_allclose(iou_per_class(logits, gt), iou_per_class(logits.detach().numpy(), gt))


def test_fake_tensor_inputs_give_same_iou_as_numpy():
    rng = np.random.default_rng(1)
    pred, gt = random_masks(rng), random_masks(rng)
    np.testing.assert_array_equal(iou_per_class(FakeTensor(pred), FakeTensor(gt)), iou_per_class(pred, gt))


def test_four_channel_prediction_is_argmax_with_background_first():
    scores = np.zeros((1, 4, 1, 4), np.float32)
    scores[0, :, 0, 0] = [0.9, 0.8, 0.0, 0.0]  # background wins
    scores[0, :, 0, 1] = [0.1, 0.7, 0.2, 0.0]  # divider
    scores[0, :, 0, 2] = [0.0, 0.0, 0.3, 0.3]  # tie -> lowest channel: ped_crossing
    scores[0, :, 0, 3] = [-5.0, -4.0, -3.0, 2.0]  # logits -> boundary
    masks = pred_masks(scores, 3)
    np.testing.assert_array_equal(masks[0, :, 0].astype(int), [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def test_three_channel_scores_threshold_inclusive_and_logit_threshold_zero():
    scores = np.array([0.2, 0.5, 0.7], np.float32).reshape(1, 1, 1, 3).repeat(3, axis=1)
    assert pred_masks(scores, 3)[0, 0, 0].tolist() == [False, True, True]
    logits = np.array([-1.0, 0.0, 2.0], np.float32).reshape(1, 1, 1, 3).repeat(3, axis=1)
    assert pred_masks(logits, 3, threshold=0.0)[0, 0, 0].tolist() == [False, True, True]
    assert pred_masks(np.array([0, 3, 1], np.int32).reshape(1, 1, 1, 3).repeat(3, 1), 3)[0, 0, 0].tolist() == [
        False,
        True,
        True,
    ]


def test_class_probabilities_auto_detects_probabilities_and_logits():
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(2, 4, 3, 5)).astype(np.float32) * 3
    soft = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(class_probabilities(logits, 3), soft[:, 1:], rtol=1e-5)
    np.testing.assert_allclose(class_probabilities(soft, 3), soft[:, 1:], rtol=1e-6)
    assert class_probabilities(np.ones((1, 3, 2, 2), np.uint8), 3) is None


def test_grid_of_a_raster_places_pixel_centres_as_the_metrics_use_them():
    grid = EgoGrid.from_shape((200, 400), (120, 60), 0.3)
    assert grid.shape == (200, 400)
    np.testing.assert_allclose(grid.pixel_to_ego([0, 199], [0, 399]), [[-59.85, -29.85], [59.85, 29.85]])
    assert EgoGrid.from_shape((200, 400), (60, 30)).resolution == pytest.approx(0.15)  # inferred: X / W
    # the band selectors are the |x| of the grid's column centres
    cols = band_columns(EgoGrid.from_shape((10, 40), (40, 10)), parse_bands((0, 10, 30)))
    assert list(cols) == ["0-10", "10-20"]
    np.testing.assert_array_equal(np.flatnonzero(cols["0-10"]), np.arange(10, 30))
    np.testing.assert_array_equal(np.flatnonzero(cols["10-20"]), [*range(10), *range(30, 40)])


# -- IoU -----------------------------------------------------------------------------------------------
def test_iou_per_class_hand_made():
    gt = np.zeros((1, 3, 2, 4), np.uint8)
    pred = np.zeros_like(gt)
    gt[0, 0, 0, :2] = 1  # divider: gt 2 px, pred 3 px, 2 shared -> 2/3
    pred[0, 0, 0, :3] = 1
    gt[0, 1, 1, :] = 1  # ped_crossing: no prediction -> 0
    # boundary: nothing anywhere -> NaN
    iou = iou_per_class(pred, gt)
    assert iou[0] == pytest.approx(2 / 3) and iou[1] == 0 and math.isnan(iou[2])
    acc = IoUAccumulator(range_m=(4, 2), bands_m=None)
    acc.update(pred, gt)
    result = acc.compute()
    assert result.miou == pytest.approx(1 / 3)  # NaN class left out
    assert math.isnan(result.to_dict()["iou"]["boundary"])


def test_iou_pools_pixels_over_samples():
    gt = np.zeros((2, 3, 10, 10), np.uint8)
    pred = np.zeros_like(gt)
    gt[0, 0, :, :] = 1  # big sample, perfect: I = U = 100
    pred[0, 0] = 1
    gt[1, 0, 0, 0] = 1  # small sample, missed: I = 0, U = 1
    iou = iou_per_class(pred, gt)
    assert iou[0] == pytest.approx(100 / 101)  # not the per-sample mean 0.5


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), split=st.integers(1, 5))
def test_accumulator_is_independent_of_batching(seed, split):
    rng = np.random.default_rng(seed)
    pred, gt = random_masks(rng, n=6), random_masks(rng, n=6)
    whole = IoUAccumulator(range_m=(40, 20))
    whole.update(pred, gt)
    parts = IoUAccumulator(range_m=(40, 20))
    parts.update(pred[:split], gt[:split])
    parts.update(FakeTensor(pred[split:]), gt[split:])
    a, b = whole.compute(), parts.compute()
    np.testing.assert_array_equal(a.iou, b.iou)
    assert a.band_iou.keys() == b.band_iou.keys()
    for label in a.band_iou:
        np.testing.assert_array_equal(a.band_iou[label], b.band_iou[label])
    assert parts.samples == 6


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_iou_is_bounded_and_one_for_identical(seed):
    rng = np.random.default_rng(seed)
    pred, gt = random_masks(rng), random_masks(rng)
    iou = iou_per_class(pred, gt)
    assert np.all((iou >= 0) & (iou <= 1))
    np.testing.assert_array_equal(iou_per_class(gt, gt), np.ones(3))


def test_bands_select_columns_by_forward_distance():
    # 120 x 60 m at 0.3 m: |x| of column centres runs 0.15 .. 59.85 m; default bands 60-90, 90-120 are off-canvas
    x = EgoGrid.make((120, 60), 0.3).column_x()
    gt = np.zeros((1, 3, 200, 400), np.uint8)
    gt[0, :, :, np.abs(x) >= 30] = 1
    pred = gt.copy()
    pred[0, 0, :, (np.abs(x) < 45) & (np.abs(x) >= 30)] = 0  # divider: half of the 30-60 band missed
    acc = IoUAccumulator(range_m=(120, 60), resolution=0.3)
    acc.update(pred, gt)
    out = acc.compute().to_dict()["iou_by_band"]
    assert list(out) == ["0-30", "30-60"]
    assert all(math.isnan(out["0-30"][c]) for c in ("divider", "ped_crossing", "boundary"))
    assert math.isnan(out["0-30"]["mean"])
    assert out["30-60"]["divider"] == pytest.approx(0.5)
    assert out["30-60"]["boundary"] == 1.0
    assert out["30-60"]["mean"] == pytest.approx((0.5 + 1 + 1) / 3)


def test_bands_cover_long_canvas_and_are_truncated():
    gt = np.ones((1, 3, 200, 800), np.uint8)
    acc = IoUAccumulator(range_m=(240, 60))
    acc.update(gt, gt)
    assert list(acc.compute().band_iou) == ["0-30", "30-60", "60-90", "90-120"]
    acc = IoUAccumulator(range_m=(100, 50), bands_m=(0, 30, 60, 90))
    acc.update(np.ones((1, 3, 100, 200), bool), np.ones((1, 3, 100, 200), bool))
    assert list(acc.compute().band_iou) == ["0-30", "30-50"]


def test_columns_outside_every_band_are_ignored():
    gt = np.zeros((1, 3, 10, 40), np.uint8)
    gt[0, 0, :, 0] = 1  # |x| = 19.5 m at 1 m/px on a 40 m patch: outside band 0-10
    acc = IoUAccumulator(range_m=(40, 10), resolution=1.0, bands_m=(0, 10))
    acc.update(np.zeros_like(gt), gt)
    result = acc.compute()
    assert result.iou[0] == 0.0
    assert math.isnan(result.band_iou["0-10"][0])


def test_empty_accumulator_is_all_nan():
    result = IoUAccumulator().compute()
    assert np.isnan(result.iou).all() and math.isnan(result.miou) and result.band_iou == {}


def test_shape_errors_are_one_line():
    gt = np.zeros((2, 3, 20, 40), np.uint8)
    with pytest.raises(ShapeMismatchError) as exc:
        iou_per_class(np.zeros((2, 3, 20, 41), np.uint8), gt)
    assert "differ" in one_line_message(exc)
    with pytest.raises(ShapeMismatchError) as exc:
        iou_per_class(np.zeros((2, 5, 20, 40)), gt)
    assert "channels" in one_line_message(exc)
    with pytest.raises(ShapeMismatchError):
        iou_per_class(gt, np.zeros((2, 4, 20, 40)))
    with pytest.raises(ShapeMismatchError):
        iou_per_class(np.zeros((20, 40)), gt)
    acc = IoUAccumulator(range_m=(40, 20))
    acc.update(gt, gt)
    with pytest.raises(ShapeMismatchError) as exc:
        acc.update(np.zeros((1, 3, 40, 80)), np.zeros((1, 3, 40, 80)))
    one_line_message(exc)
    with pytest.raises(ShapeMismatchError) as exc:
        IoUAccumulator(range_m=(120, 60), resolution=0.3).update(gt, gt)
    assert "120x60" in one_line_message(exc)


@pytest.mark.parametrize("bands", [(30,), (0, 30, 20), (-5, 10), ("a", "b"), (0, float("nan"))])
def test_bad_bands_raise_config_error_naming_the_parameter(bands):
    with pytest.raises(ConfigError) as exc:
        IoUAccumulator(bands_m=bands)
    assert "bands_m" in one_line_message(exc)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(range_m=(120, -60)), "range_m"),
        (dict(range_m=(120,)), "range_m"),
        (dict(range_m=(120, 60), resolution=0), "resolution"),
        (dict(threshold=float("nan")), "threshold"),
    ],
)
def test_bad_configuration_names_the_parameter(kwargs, name):
    with pytest.raises(ConfigError) as exc:
        IoUAccumulator(**kwargs)
    assert name in one_line_message(exc)


# -- today's figures, reset, merge ---------------------------------------------------------------------
PINNED_IOU = [0.7667031763417306, 0.6156561780506523, 0.5729397713700733]


def test_figures_are_those_of_sdprior_0_1():
    # Obtained with sdprior 0.1 (commit cb4e33a, before the EgoGrid / merge refactor) by running
    # IoUAccumulator((60, 30), 0.3, bands=(0, 10, 20, 30)).update(*regression_input()) and printing
    # compute() with repr(); intersections and unions are exact pixel counts.
    scores, gt = regression_input()
    acc = IoUAccumulator((60, 30), 0.3, bands_m=(0, 10, 20, 30))
    acc.update(scores, gt)
    result = acc.compute()
    assert result.intersection.tolist() == [4200, 4011, 3358]
    assert result.union.tolist() == [5478, 6515, 5861]
    assert result.iou.tolist() == PINNED_IOU
    assert {k: v.tolist() for k, v in result.band_iou.items()} == {
        "0-10": [0.7102294826915597, 0.6274509803921569, 0.5940277284038393],
        "10-20": [0.8188904172397983, 0.6257261410788382, 0.5672766415500539],
        "20-30": [0.8099173553719008, 0.5578947368421052, 0.5319327731092437],
    }


def assert_same_figures(a: IoUAccumulator, b: IoUAccumulator) -> None:
    ra, rb = a.compute(), b.compute()
    np.testing.assert_array_equal(ra.intersection, rb.intersection)
    np.testing.assert_array_equal(ra.union, rb.union)
    np.testing.assert_array_equal(ra.iou, rb.iou)
    assert ra.band_iou.keys() == rb.band_iou.keys()
    for label in ra.band_iou:
        np.testing.assert_array_equal(ra.band_iou[label], rb.band_iou[label])
    assert a.samples == b.samples


@pytest.mark.parametrize("split", [1, 2, 4])
def test_merging_disjoint_accumulators_equals_one_accumulator(split):
    scores, gt = regression_input()
    bands = (0, 10, 20, 30)
    whole = IoUAccumulator((60, 30), bands_m=bands)
    whole.update(scores, gt)
    first, second = IoUAccumulator((60, 30), bands_m=bands), IoUAccumulator((60, 30), bands_m=bands)
    first.update(scores[:split], gt[:split])
    second.update(FakeTensor(scores[split:]), gt[split:])
    # as after torch.distributed.all_gather_object: the state travels pickled
    merged = pickle.loads(pickle.dumps(first)).merge(pickle.loads(pickle.dumps(second)))
    assert_same_figures(merged, whole)
    assert merged.samples == 5 and merged.compute().iou.tolist() == PINNED_IOU


def test_merge_with_an_empty_accumulator_and_reset():
    scores, gt = regression_input()
    reference = IoUAccumulator((60, 30))
    reference.update(scores, gt)
    full = IoUAccumulator((60, 30))
    full.update(scores, gt)
    assert_same_figures(full.merge(IoUAccumulator((60, 30))), reference)  # full + empty
    merged = IoUAccumulator((60, 30)).merge(full)  # empty + full
    assert_same_figures(merged, reference)
    full.update(scores, gt)  # the merged accumulator does not share full's arrays
    assert_same_figures(merged, reference)
    full.reset()
    assert full.samples == 0 and full.grid is None and np.isnan(full.compute().iou).all()
    full.update(scores, gt)
    assert_same_figures(full, reference)


def test_merge_refuses_other_configurations_and_grids():
    scores, gt = regression_input()
    acc = IoUAccumulator((60, 30))
    for other in (IoUAccumulator((60, 30), bands_m=(0, 10)), IoUAccumulator((60, 30), threshold=0.3), IoUAccumulator()):
        with pytest.raises(ConfigError) as exc:
            acc.merge(other)
        assert "configuration" in one_line_message(exc)
    with pytest.raises(ConfigError):
        acc.merge("not an accumulator")
    acc.update(scores, gt)
    other = IoUAccumulator((60, 30))
    other.update(np.zeros((1, 3, 50, 100), np.uint8), np.zeros((1, 3, 50, 100), np.uint8))
    with pytest.raises(ShapeMismatchError) as exc:
        acc.merge(other)
    assert "canvas size" in one_line_message(exc)
