"""The weight-free map realism measure (sdprior.metrics.realism): skeleton-length ratio and fragments per
100 m of GT per class and band, accumulated, merged, in the Evaluator and in ``sdprior eval-rasters``."""

from __future__ import annotations

import functools
import json
import math
import pickle

import cv2
import numpy as np
import pytest
from conftest import FakeTensor, run_cli
from hypothesis import given
from hypothesis import strategies as st
from metrics_helpers import synthetic_rasters

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError, ShapeMismatchError
from sdprior.grid import EgoGrid
from sdprior.metrics import Evaluator, RealismAccumulator, evaluate

RANGE = (120.0, 30.0)  # 50 x 200 px at 0.6 m: columns 50..149 are |x| < 30 m, the rest 30-60 m
RES = 0.6
GRID = EgoGrid.make(RANGE, RES)
H, W = GRID.shape


def canvas(n: int = 1) -> np.ndarray:
    return np.zeros((n, 3, H, W), np.uint8)


def line(raster: np.ndarray, c: int, p0: tuple[int, int], p1: tuple[int, int], thickness: int = 3, i: int = 0):
    """Draw a line (x = column, y = row) into sample ``i``, class ``c``."""
    cv2.line(raster[i, c], p0, p1, 1, thickness)
    return raster


def realism(pred: np.ndarray, gt: np.ndarray, **options) -> dict:
    acc = RealismAccumulator(RANGE, RES, **options)
    acc.update(pred, gt)
    return acc.compute().to_dict()


def test_bands_are_those_of_iou_by_band():
    out = Evaluator(GRID, ap=False, realism=True)
    out.update(canvas(), canvas())
    result = out.result()
    assert list(result["realism"]["by_band"]) == list(result["iou_by_band"]) == ["0-30", "30-60"]


def test_perfect_prediction_scores_ratio_one_and_the_gts_fragment_rate():
    gt = synthetic_rasters(3, 4, shape=(H, W), thickness=3)
    r = realism(gt, gt)
    for level in (r, *r["by_band"].values()):
        for c in CLASSES:
            assert level["gt_length_m"][c] > 0
            assert level["length_ratio"][c] == 1.0
            assert level["fragments_per_100m"][c] == level["gt_fragments_per_100m"][c] > 0
            assert level["pred_pieces"][c] == level["gt_pieces"][c]


def test_straight_lines_have_their_pixel_path_length():
    gt = canvas()
    line(gt, 0, (60, 10), (100, 10), thickness=1)  # 41 px: 40 steps of 0.6 m
    line(gt, 1, (60, 20), (80, 40), thickness=1)  # 45°: 20 diagonal steps
    r = realism(gt, gt)
    assert r["gt_length_m"]["divider"] == pytest.approx(40 * RES)
    assert r["gt_length_m"]["ped_crossing"] == pytest.approx(20 * math.sqrt(2) * RES)
    assert r["gt_length_m"]["boundary"] == 0.0 and math.isnan(r["length_ratio"]["boundary"])
    assert r["gt_pieces"] == {"divider": 1, "ped_crossing": 1, "boundary": 0}


@pytest.mark.parametrize("k", [2, 3, 5])
def test_a_divider_broken_into_k_pieces_has_k_times_the_fragments(k):
    gt = line(canvas(), 0, (55, 25), (145, 25))  # within 0-30 m
    pred = gt.copy()
    for edge in np.linspace(55, 145, k + 1)[1:-1].round().astype(int):
        pred[0, 0, :, edge - 2 : edge + 2] = 0  # k - 1 gaps of 4 px
    r = realism(pred, gt)
    for level in (r, r["by_band"]["0-30"]):
        assert level["gt_pieces"]["divider"] == 1 and level["pred_pieces"]["divider"] == k
        assert level["fragments_per_100m"]["divider"] == pytest.approx(k * level["gt_fragments_per_100m"]["divider"])
        assert level["length_ratio"]["divider"] < 1.0  # the gaps miss some line


def test_doubled_and_wavy_lines_raise_the_length_ratio():
    gt = line(canvas(), 0, (20, 25), (180, 25))
    doubled = line(gt.copy(), 0, (20, 35), (180, 35))
    assert realism(doubled, gt)["length_ratio"]["divider"] == pytest.approx(2.0, abs=0.02)
    x = np.arange(20, 181)
    wave = np.stack([x, 25 + 8 * np.sin(x / 6.0)], axis=1).round().astype(np.int32)
    wavy = canvas()
    cv2.polylines(wavy[0, 0], [wave], False, 1, 3)
    r = realism(wavy, gt)
    assert r["length_ratio"]["divider"] > 1.5
    assert r["pred_pieces"]["divider"] == r["gt_pieces"]["divider"] == 1


def test_an_empty_prediction_scores_ratio_zero():
    gt = synthetic_rasters(5, 2, shape=(H, W), thickness=3)
    r = realism(np.zeros_like(gt), gt)
    for level in (r, *r["by_band"].values()):
        for c in CLASSES:
            assert level["length_ratio"][c] == 0.0 and level["fragments_per_100m"][c] == 0.0
            assert level["gt_fragments_per_100m"][c] > 0


def test_band_clipping():
    far = line(canvas(), 0, (160, 20), (195, 30))  # columns 160-195: 36-57 m ahead, only 30-60
    r = realism(far, far)
    near, mid = r["by_band"]["0-30"], r["by_band"]["30-60"]
    assert near["gt_length_m"]["divider"] == near["pred_length_m"]["divider"] == 0.0
    assert near["gt_pieces"]["divider"] == near["pred_pieces"]["divider"] == 0
    assert math.isnan(near["length_ratio"]["divider"]) and math.isnan(near["fragments_per_100m"]["divider"])
    assert mid["gt_length_m"]["divider"] == r["gt_length_m"]["divider"] > 0
    # a line across the 30 m edge (columns 120..149 | 150..180): its band lengths add up to its length
    # (the step across the edge counts half on each side), one piece on each side
    across = line(canvas(), 0, (120, 25), (180, 25), thickness=1)
    r = realism(across, across)
    lengths = [r["by_band"][b]["gt_length_m"]["divider"] for b in ("0-30", "30-60")]
    assert r["gt_length_m"]["divider"] == pytest.approx(60 * RES)
    assert lengths == pytest.approx([29.5 * RES, 30.5 * RES])
    assert [r["by_band"][b]["gt_pieces"]["divider"] for b in ("0-30", "30-60")] == [1, 1]
    # behind the ego vehicle counts by |x|: the rear 30-60 m and the front 30-60 m are separate pieces
    both = line(line(canvas(), 0, (5, 10), (40, 10)), 0, (160, 10), (195, 10))
    assert realism(both, both)["by_band"]["30-60"]["gt_pieces"]["divider"] == 2


def test_merge_of_two_halves_equals_one_pass():
    gt = synthetic_rasters(7, 6, shape=(H, W), thickness=3)
    pred = np.roll(gt, 3, axis=3)
    pred[::2, 0, :, ::25] = 0  # break some dividers
    whole = RealismAccumulator(RANGE, RES)
    whole.update(pred, gt)
    halves = []
    for lo, hi in ((0, 2), (2, 6)):
        acc = RealismAccumulator(RANGE, RES)
        acc.update(FakeTensor(pred[lo:hi]), FakeTensor(gt[lo:hi]))
        halves.append(pickle.loads(pickle.dumps(acc)))
    halves.append(RealismAccumulator(RANGE, RES))  # a rank without samples
    merged = functools.reduce(RealismAccumulator.merge, halves[1:], halves[0])
    assert merged.samples == whole.samples == 6
    assert merged.compute().to_dict() == whole.compute().to_dict()
    merged.reset()
    empty = RealismAccumulator(RANGE, RES).compute().to_dict()
    assert merged.samples == 0 and json.dumps(merged.compute().to_dict()) == json.dumps(empty)  # NaN != NaN
    with pytest.raises(ConfigError, match="spur_px"):
        whole.merge(RealismAccumulator(RANGE, RES, spur_px=0))
    any_resolution = RealismAccumulator(RANGE)  # resolution: range / width
    any_resolution.update(pred[:1], gt[:1])
    with pytest.raises(ShapeMismatchError, match="canvas size changed"):
        any_resolution.update(np.zeros((1, 3, 25, 100), np.uint8), np.zeros((1, 3, 25, 100), np.uint8))


@pytest.mark.parametrize(
    "options, name",
    [
        (dict(spur_px=-1), "spur_px"),
        (dict(min_pixels=0), "min_pixels"),
        (dict(bands_m=(30, 10)), "bands_m"),
        (dict(threshold=float("nan")), "threshold"),
        (dict(range_m=(0, 30)), "range_m"),
        (dict(resolution=-1.0), "resolution"),
    ],
)
def test_bad_options_raise_config_error_naming_the_parameter(options, name):
    kwargs = {"range_m": RANGE, **options}
    with pytest.raises(ConfigError, match=name):
        RealismAccumulator(**kwargs)


@given(
    x0=st.integers(52, 108),
    x1=st.integers(52, 108),
    dy=st.integers(-12, 12),
    length=st.integers(5, 40),
    row=st.integers(13, 36),
    thickness=st.integers(1, 4),
)
def test_translation_along_x_within_a_band_keeps_length_and_pieces(x0, x1, dy, length, row, thickness):
    """A line moved along x, staying inside 0-30 m (columns 50..149), keeps its length and pieces."""

    def drawn(start: int) -> np.ndarray:
        return line(canvas(), 0, (start, row), (start + length, row + dy), thickness)

    base, moved = realism(drawn(x0), drawn(x0)), realism(drawn(x1), np.zeros((1, 3, H, W), np.uint8))
    assert base["gt_length_m"]["divider"] > 0
    assert moved["pred_length_m"]["divider"] == base["gt_length_m"]["divider"]
    assert moved["pred_pieces"]["divider"] == base["gt_pieces"]["divider"]
    assert moved["by_band"]["0-30"]["pred_length_m"] == base["gt_length_m"]


# -- Evaluator and CLI ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rasters():
    gt = synthetic_rasters(11, 5, shape=(H, W), thickness=3, max_lines=2)
    pred = np.roll(gt, 2, axis=2)
    pred[1::2, 0, :, ::20] = 0
    return pred, gt


def test_evaluator_json_is_unchanged_without_realism(rasters):
    pred, gt = rasters
    plain = evaluate(pred, gt, GRID, batch_size=2, ap=False)
    assert "realism" not in plain
    with_realism = evaluate(pred, gt, GRID, batch_size=2, ap=False, realism=True)
    realism_part = with_realism.pop("realism")
    assert json.dumps(with_realism) == json.dumps(plain)
    assert set(realism_part) == {
        "length_ratio",
        "fragments_per_100m",
        "gt_fragments_per_100m",
        "pred_length_m",
        "gt_length_m",
        "pred_pieces",
        "gt_pieces",
        "by_band",
    }
    assert realism_part == _none_for_nan(realism(pred, gt))


def _none_for_nan(obj):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _none_for_nan(v) for k, v in obj.items()}
    return obj


def test_evaluator_realism_merges_resets_and_reads_instance_ids_as_masks(rasters):
    pred, gt = rasters
    expected = evaluate(pred, gt, GRID, ap=False, realism=True)
    ranks = []
    for lo, hi in ((0, 3), (3, 5)):
        ev = Evaluator(GRID, ap=False, realism=True)
        ev.update(pred[lo:hi], gt[lo:hi])
        ranks.append(pickle.loads(pickle.dumps(ev)))
    assert ranks[0].merge(ranks[1]).result() == expected
    with pytest.raises(ConfigError, match="realism"):
        Evaluator(GRID, ap=False).merge(Evaluator(GRID, ap=False, realism=True))
    ranks[0].reset()
    assert ranks[0].result() == Evaluator(GRID, ap=False, realism=True).result()
    ids = evaluate(pred * 7, gt * 3, GRID, ap=False, realism=True, pred_instance_ids=True, gt_instance_ids=True)
    assert ids["realism"] == expected["realism"]


def test_cli_realism_flag(rasters, capsys, tmp_path):
    pred, gt = rasters
    np.save(tmp_path / "pred.npy", pred)
    np.save(tmp_path / "gt.npy", gt)
    argv = ("eval-rasters", tmp_path / "pred.npy", tmp_path / "gt.npy", "--range", "120x30", "--no-ap", "--quiet")
    code, out, err = run_cli(capsys, *argv, "--json")
    assert code == 0 and err == "" and "realism" not in json.loads(out)
    code, out, err = run_cli(capsys, *argv, "--json", "--realism", "--batch", "2")
    assert code == 0 and err == ""
    assert json.loads(out)["realism"] == evaluate(pred, gt, GRID, ap=False, realism=True)["realism"]
    code, out, _ = run_cli(capsys, *argv, "--realism")
    assert code == 0
    for text in ("length pred/GT", "frag./100m p/GT", "0-30 m", "30-60 m"):
        assert text in out
    assert "length pred/GT" not in run_cli(capsys, *argv)[1]
