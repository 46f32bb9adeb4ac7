"""The metrics on real fixture ground truth (the nuScenes fixture map, the Argoverse 2 log): ground truth
scored against itself in the same form is perfect, instance ids need not be consecutive, and scoring
masks against instance ids (a known cost) warns."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import AV2_LOG, BOSTON_MAP, run_cli

from sdprior.grid import EgoGrid
from sdprior.metrics import MetricWarning, evaluate

GRID = EgoGrid.make((120, 60), 0.3)  # sdprior gt's default patch


@pytest.fixture(scope="module", params=["nuscenes", "av2"])
def ground_truth(request, nuscenes_samples) -> tuple[np.ndarray, np.ndarray]:
    """(masks, instance ids) of real HD-map ground truth: 24 nuScenes fixture samples, or every 100th pose
    of the AV2 log (27 poses)."""
    from sdprior.poses.av2 import AV2Log
    from sdprior.raster import rasterize_hdmap

    if request.param == "nuscenes":
        hdmap, poses = BOSTON_MAP, nuscenes_samples.poses[::3]
    else:
        hdmap, poses = AV2_LOG, AV2Log(AV2_LOG).poses[::100]
    raster = rasterize_hdmap(hdmap, poses, instances=True, grid=GRID)
    assert raster.instances is not None and raster.semantic.any(axis=(0, 2, 3)).all()
    return raster.semantic, raster.instances


def _map(pred: np.ndarray, gt: np.ndarray, **options) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("error", MetricWarning)  # the same form on both sides: no warning
        return evaluate(pred, gt, GRID, bands_m=None, **options)


def test_masks_against_themselves_score_one(ground_truth):
    masks, _ = ground_truth
    result = _map(masks, masks)
    assert result["map"] == 1.0 and result["miou"] == 1.0


def test_instance_ids_against_themselves_score_one_whatever_the_ids(ground_truth):
    """Also with ids as an embedding head's clustering gives them: arbitrary, sparse, large, repeated across
    classes, int64 or whole-valued float32."""
    _, ids = ground_truth
    ids_options = dict(pred_instance_ids=True, gt_instance_ids=True)
    expected = _map(ids, ids, **ids_options)
    assert expected["map"] == 1.0 and expected["miou"] == 1.0
    assert all(v == 1.0 for per_class in expected["ap"].values() for v in per_class.values())
    rng = np.random.default_rng(3)
    relabelled = np.zeros(ids.shape, np.int64)
    for c in range(ids.shape[1]):
        values = np.unique(ids[:, c])
        new = np.concatenate([[0], rng.choice(10**9, size=len(values) - 1, replace=False) + 1])
        relabelled[:, c] = new[np.searchsorted(values, ids[:, c])]
    assert _map(relabelled, ids, **ids_options) == expected
    small = (relabelled[:4] % 5000).astype(np.float32)  # whole-valued floats (ids may collide: fewer instances)
    assert _map(small, small, **ids_options)["map"] == 1.0


def test_masks_against_instance_ids_warn_of_the_cost(ground_truth):
    masks, ids = ground_truth
    with pytest.warns(MetricWarning, match="prediction masks against ground-truth instance ids") as record:
        result = evaluate(masks, ids, GRID, gt_instance_ids=True)
    assert len(record) == 1 and "--pred-instance-ids" in str(record[0].message)
    assert result["miou"] == 1.0 and result["map"] < 0.8  # touching lines merge, junctions split them
    with pytest.warns(MetricWarning, match="prediction instance ids against ground-truth masks"):
        evaluate(ids, masks, GRID, pred_instance_ids=True, ap=True)


def test_command_warns_in_one_line_when_the_sides_differ(ground_truth, tmp_path, capsys):
    masks, ids = ground_truth
    np.save(tmp_path / "m.npy", masks[:4])
    np.save(tmp_path / "i.npy", ids[:4])
    status, out, err = run_cli(capsys, "eval-rasters", tmp_path / "m.npy", tmp_path / "i.npy", "--gt-instance-ids")
    lines = err.splitlines()
    assert status == 0 and "mAP" in out
    assert len(lines) == 1 and lines[0].startswith("sdprior: warning: AP of prediction masks against"), err
    assert "--pred-instance-ids" in lines[0] and "%" in lines[0]
    for argv in ([], ["--gt-instance-ids", "--pred-instance-ids"]):
        pred = tmp_path / ("i.npy" if argv else "m.npy")
        status, _, err = run_cli(capsys, "eval-rasters", pred, tmp_path / ("i.npy" if argv else "m.npy"), *argv)
        assert status == 0 and err == ""


def test_a_binary_mask_given_as_instance_ids_warns(ground_truth):
    masks, ids = ground_truth
    with pytest.warns(MetricWarning) as record:
        evaluate(ids, masks, GRID, pred_instance_ids=True, gt_instance_ids=True, ap=False)
    assert any("holds only the ids 0 and 1" in str(w.message) for w in record)


def test_logits_thresholded_as_probabilities_warn(ground_truth):
    masks, _ = ground_truth
    logits = np.where(masks[:4] > 0, 4.0, -4.0).astype(np.float32)
    with pytest.warns(MetricWarning, match="logits"):
        evaluate(logits, masks[:4], GRID, ap=False)
    assert _map(logits, masks[:4], threshold=0.0, ap=False)["miou"] == 1.0
