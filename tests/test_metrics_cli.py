"""``sdprior eval-rasters``: tables, JSON, batching and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import NUSCENES_ROOT, assert_one_line_error
from conftest import run_cli as run_sdprior
from metrics_helpers import synthetic_rasters

from sdprior.classes import CLASSES
from sdprior.metrics import APAccumulator, IoUAccumulator


@pytest.fixture()
def files(tmp_path):
    gt = synthetic_rasters(0, 7, shape=(100, 200), thickness=3, max_lines=2)
    gt[:, 1] = 0  # no ped crossings anywhere: NaN IoU and AP -> null
    pred = np.roll(gt, 2, axis=2)
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "pred.npy", pred)
    return tmp_path / "pred.npy", tmp_path / "gt.npy", pred, gt


def run_cli(capsys, *argv):
    """``sdprior eval-rasters ARGV...``: (status, stdout, stderr)."""
    return run_sdprior(capsys, "eval-rasters", *argv)


def test_json_output_matches_the_library(files, capsys):
    pred_file, gt_file, pred, gt = files
    code, out, err = run_cli(capsys, pred_file, gt_file, "--range", "60x30", "--json", "--batch", "3")
    assert code == 0 and err == ""
    result = json.loads(out)
    assert {"iou", "miou", "iou_by_band", "ap", "map"} <= set(result)
    iou = IoUAccumulator(range_m=(60, 30))
    iou.update(pred, gt)
    expected_iou = iou.compute()
    assert result["iou"]["divider"] == pytest.approx(expected_iou.iou[0])
    assert result["iou"]["ped_crossing"] is None
    assert result["miou"] == pytest.approx(expected_iou.miou)
    assert list(result["iou_by_band"]) == ["0-30"]
    assert set(result["iou_by_band"]["0-30"]) == {*CLASSES, "mean"}
    ap = APAccumulator(range_m=(60, 30))
    ap.update(pred, gt)
    expected_ap = ap.compute()
    assert result["ap"]["boundary"] == pytest.approx(
        {"0.5": expected_ap.ap[2, 0], "1": expected_ap.ap[2, 1], "1.5": expected_ap.ap[2, 2]}
    )
    assert result["ap"]["ped_crossing"] == {"0.5": None, "1": None, "1.5": None}
    assert result["map"] == pytest.approx(expected_ap.map)
    assert result["samples"] == 7


def test_batch_size_does_not_change_results(files, capsys):
    pred_file, gt_file, _, _ = files
    outputs = [
        json.loads(run_cli(capsys, pred_file, gt_file, "--range", "60x30", "--json", "--batch", b)[1]) for b in (1, 64)
    ]
    assert outputs[0] == outputs[1]


def test_table_output_and_options(files, capsys):
    pred_file, gt_file, _, _ = files
    code, out, _ = run_cli(
        capsys,
        pred_file,
        gt_file,
        "--range",
        "60x30",
        "--res",
        "0.3",
        "--bands",
        "0,10,20,40",
        "--thresholds",
        "1,2",
        "--interp",
        "10point",
    )
    assert code == 0
    for text in (
        "IoU (%)",
        "AP (%)",
        "divider",
        "boundary",
        "0-10 m",
        "10-20 m",
        "20-30 m",
        "CD < 1 m",
        "CD < 2 m",
        "mAP:",
    ):
        assert text in out
    assert "10point" in out


def test_no_ap_and_four_channel_scores(files, capsys, tmp_path):
    _, gt_file, pred, _ = files
    scores = np.concatenate([1 - pred.max(axis=1, keepdims=True), pred], axis=1).astype(np.float32)
    np.save(tmp_path / "scores.npy", scores)
    code, out, _ = run_cli(capsys, tmp_path / "scores.npy", gt_file, "--range", "60x30", "--json", "--no-ap")
    result = json.loads(out)
    assert code == 0 and result["ap"] is None and result["map"] is None
    # arg-max makes classes exclusive: where classes overlap, the first channel wins
    label = scores.argmax(axis=1)
    one_hot = (label[:, None] == np.arange(1, 4)[None, :, None, None]).astype(np.uint8)
    np.save(tmp_path / "one_hot.npy", one_hot)
    _, masks_out, _ = run_cli(capsys, tmp_path / "one_hot.npy", gt_file, "--range", "60x30", "--json", "--no-ap")
    assert result["iou"] == json.loads(masks_out)["iou"]


def errors_of(capsys, *argv) -> str:
    """The one-line error of ``sdprior eval-rasters ARGV...`` (nothing on stdout)."""
    code, out, err = run_cli(capsys, *argv)
    assert out == ""
    return assert_one_line_error(code, err)


# the one-line errors of bad files, values and arguments: tests/test_bad_inputs_metrics.py (table-driven)


def test_cache_directories_are_read_through_the_cache(capsys, tmp_path, boston_store):
    """GT from a real `sdprior cache ... --hdmap` directory equals GT from the same rasters as .npy."""
    cache_dir = tmp_path / "cache"
    status, _, err = run_sdprior(
        capsys,
        "cache",
        "--sdmap",
        boston_store,
        "--dataroot",
        NUSCENES_ROOT,
        "--hdmap",
        "auto",
        "--out",
        cache_dir,
        "--chunk-size",
        "16",
    )
    assert status == 0, err
    from sdprior.cache import CacheDataset

    ds = CacheDataset(cache_dir)
    gt = np.stack([ds[i]["gt"] for i in range(len(ds))])
    gt_file = tmp_path / "gt.npy"
    np.save(gt_file, gt)
    expected = json.loads(run_cli(capsys, gt_file, gt_file, "--json", "--no-ap")[1])
    code, out, _ = run_cli(capsys, gt_file, cache_dir, "--json", "--no-ap", "--batch", "5")
    assert code == 0 and json.loads(out) == expected and expected["miou"] == 1.0
    assert "no array pred" in errors_of(capsys, cache_dir, gt_file)
