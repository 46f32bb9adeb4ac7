"""The evaluation loop in the library (sdprior.metrics.Evaluator / evaluate / load_rasters): the very
object ``sdprior eval-rasters --json`` prints, batching, reset, merge across ranks, raster reading."""

from __future__ import annotations

import functools
import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
from conftest import FakeTensor, one_line_message, run_cli
from metrics_helpers import instance_input, regression_input

from sdprior.errors import ConfigError, InputFileError, ShapeMismatchError
from sdprior.grid import EgoGrid
from sdprior.metrics import CacheRasters, Evaluator, evaluate, load_rasters

GRID = EgoGrid.make((60, 30), 0.3)  # the 100 x 200 px rasters of regression_input()

# Obtained with sdprior 0.1 (commit cb4e33a, before the library evaluation loop existed): the output of
# ``sdprior eval-rasters scores.npy gt.npy --range 60x30 --json`` on regression_input() saved with
# numpy.save (DEFAULT_JSON), and of ``sdprior eval-rasters pred4.npy gt.npy --range 60x30 --bands 0,10,20
# --interp 10point --thresholds 0.5,2 --json`` with pred4 = [1 - scores.max(axis=1), scores] (OPTIONS_JSON).
DEFAULT_JSON = {
    "samples": 5,
    "iou": {"divider": 0.7667031763417306, "ped_crossing": 0.6156561780506523, "boundary": 0.5729397713700733},
    "miou": 0.651766375254152,
    "iou_by_band": {
        "0-30": {
            "divider": 0.7667031763417306,
            "ped_crossing": 0.6156561780506523,
            "boundary": 0.5729397713700733,
            "mean": 0.651766375254152,
        }
    },
    "ap": {
        "divider": {"0.5": 0.6464646464646465, "1": 0.8181818181818181, "1.5": 0.8181818181818181},
        "ped_crossing": {"0.5": 0.6000000000000001, "1": 0.9375, "1.5": 0.9375},
        "boundary": {"0.5": 0.5005228758169934, "1": 0.762962962962963, "1.5": 0.762962962962963},
    },
    "map": 0.7538085649523557,
    "config": {
        "range_m": [60.0, 30.0],
        "resolution_m": 0.3,
        "canvas_px": [100, 200],
        "thresholds_m": [0.5, 1.0, 1.5],
        "step_m": 0.25,
        "interpolation": "all",
    },
}
OPTIONS_JSON = {
    "samples": 5,
    "iou": {"divider": 0.742443671002015, "ped_crossing": 0.6037560142790626, "boundary": 0.5628114796356762},
    "miou": 0.6363370549722512,
    "iou_by_band": {
        "0-10": {
            "divider": 0.6872556684910086,
            "ped_crossing": 0.6128281821203058,
            "boundary": 0.5825556353194544,
            "mean": 0.6275464953102562,
        },
        "10-20": {
            "divider": 0.7936580882352942,
            "ped_crossing": 0.6173405585660692,
            "boundary": 0.5529028757460662,
            "mean": 0.6546338408491432,
        },
    },
    "ap": {
        "divider": {"0.5": 0.047857142857142855, "2": 0.18285714285714286},
        "ped_crossing": {"0.5": 0.16875, "2": 0.3651808242220353},
        "boundary": {"0.5": 0.10571428571428572, "2": 0.3841904346743057},
    },
    "map": 0.20909163838748537,
    "config": {
        "range_m": [60.0, 30.0],
        "resolution_m": 0.3,
        "canvas_px": [100, 200],
        "thresholds_m": [0.5, 2.0],
        "step_m": 0.25,
        "interpolation": "10point",
    },
}
OPTIONS = dict(bands_m=(0, 10, 20), interpolation="10point", thresholds_m=(0.5, 2))


def four_channel(scores: np.ndarray) -> np.ndarray:
    return np.concatenate([1 - scores.max(axis=1, keepdims=True), scores], axis=1)


@pytest.fixture()
def files(tmp_path):
    scores, gt = regression_input()
    scores[:, 1] = gt[:, 1] = 0  # no ped crossings anywhere: NaN IoU and AP -> None / null
    paths = {"scores": tmp_path / "scores.npy", "pred4": tmp_path / "pred4.npy", "gt": tmp_path / "gt.npy"}
    np.save(paths["scores"], scores)
    np.save(paths["pred4"], four_channel(scores))
    np.save(paths["gt"], gt)
    return paths


def cli_json(capsys, *argv) -> dict:
    status, out, err = run_cli(capsys, "eval-rasters", *argv, "--json")
    assert status == 0 and err == "", err
    return json.loads(out)


# -- the figures of sdprior 0.1 ------------------------------------------------------------------------
def test_evaluate_gives_the_json_of_sdprior_0_1():
    scores, gt = regression_input()
    assert evaluate(scores, gt, GRID) == DEFAULT_JSON
    assert evaluate(four_channel(scores), gt, GRID, batch_size=2, **OPTIONS) == OPTIONS_JSON
    no_ap = evaluate(scores, gt, GRID, ap=False)
    assert no_ap == {**DEFAULT_JSON, "ap": None, "map": None}


def test_evaluator_result_is_json_with_none_for_nan():
    scores, gt = regression_input()
    scores[:, 1] = gt[:, 1] = 0
    result = Evaluator(GRID).result()  # nothing added: every figure is None
    assert result["samples"] == 0 and result["miou"] is None and result["map"] is None
    assert result["iou"] == {"divider": None, "ped_crossing": None, "boundary": None}
    evaluator = Evaluator(GRID)
    evaluator.update(scores, gt)
    result = evaluator.result()
    assert result["iou"]["ped_crossing"] is None and result["ap"]["ped_crossing"] == {
        "0.5": None,
        "1": None,
        "1.5": None,
    }
    assert json.loads(json.dumps(result, allow_nan=False)) == result
    assert list(result) == ["samples", "iou", "miou", "iou_by_band", "ap", "map", "config"]


# -- the library loop is what eval-rasters runs --------------------------------------------------------
@pytest.mark.parametrize(
    "pred, argv, options",
    [
        ("scores", (), {}),
        ("pred4", ("--bands", "0,10,20", "--interp", "10point", "--thresholds", "0.5,2"), OPTIONS),
        (
            "scores",
            ("--res", "0.3", "--threshold", "0.7", "--step", "0.5", "--batch", "2"),
            dict(threshold=0.7, step_m=0.5),
        ),
        ("scores", ("--no-ap",), dict(ap=False)),
    ],
)
def test_evaluate_equals_eval_rasters_json_on_the_same_files(files, capsys, pred, argv, options):
    expected = cli_json(capsys, files[pred], files["gt"], "--range", "60x30", *argv)
    assert expected["iou"]["ped_crossing"] is None
    result = evaluate(load_rasters(files[pred], "pred"), load_rasters(files["gt"]), GRID, **options)
    assert result == expected
    # a model's validation: tensors on an accelerator, fed batch by batch, the evaluator built the same way
    evaluator = Evaluator(GRID, **options)
    p, g = np.load(files[pred]), np.load(files["gt"])
    for start in (0, 3):
        evaluator.update(FakeTensor(p[start : start + 3]), FakeTensor(g[start : start + 3]))
    assert evaluator.result() == expected


def test_torch_tensors_give_the_same_result():
    torch = pytest.importorskip("torch")
    scores, gt = regression_input()
    assert evaluate(torch.from_numpy(scores).requires_grad_(), torch.from_numpy(gt), GRID, batch_size=2) == DEFAULT_JSON


def test_instance_ids_as_eval_rasters_scores_them(tmp_path, capsys):
    pred, gt, _ = instance_input()
    np.save(tmp_path / "pred.npy", pred)
    np.save(tmp_path / "gt.npy", gt)
    flags = ("--pred-instance-ids", "--gt-instance-ids")
    expected = cli_json(capsys, tmp_path / "pred.npy", tmp_path / "gt.npy", "--range", "60x30", *flags)
    assert evaluate(pred, gt, GRID, pred_instance_ids=True, gt_instance_ids=True) == expected
    # each id is one instance: not the same as tracing the masks
    assert evaluate(pred, gt, GRID)["ap"] != expected["ap"]


def test_batch_size_and_progress(files):
    scores, gt = np.load(files["scores"], mmap_mode="r"), np.load(files["gt"], mmap_mode="r")
    calls = []
    whole = evaluate(scores, gt, GRID, batch_size=64)
    assert evaluate(scores, gt, GRID, batch_size=2, progress=lambda done, total: calls.append((done, total))) == whole
    assert calls == [(2, 5), (4, 5), (5, 5)]
    with pytest.raises(ConfigError) as exc:
        evaluate(scores, gt, GRID, batch_size=0)
    assert "batch_size" in one_line_message(exc)


def test_progress_bar_goes_to_stderr(files, capsys):
    scores, gt = load_rasters(files["scores"]), load_rasters(files["gt"])
    evaluate(scores, gt, GRID, batch_size=2, progress=True, ap=False)
    out, err = capsys.readouterr()
    assert out == "" and "5/5" in err


# -- reset and merge -----------------------------------------------------------------------------------
@pytest.mark.parametrize("splits", [(0, 2, 5), (0, 1, 3, 5), (0, 4, 5)])
def test_merged_evaluators_of_ranks_give_the_whole_result(splits):
    """Each rank evaluates its shard; all_gather_object pickles the evaluators; rank 0 merges them."""
    scores, gt = regression_input()
    ranks = []
    for lo, hi in zip(splits, splits[1:]):
        evaluator = Evaluator(GRID, **OPTIONS)
        evaluator.update(four_channel(scores)[lo:hi], gt[lo:hi])
        ranks.append(pickle.loads(pickle.dumps(evaluator)))
    ranks.append(Evaluator(GRID, **OPTIONS))  # a rank with no sample
    merged = functools.reduce(Evaluator.merge, ranks[1:], ranks[0])
    assert merged.result() == OPTIONS_JSON


def test_reset_forgets_everything():
    scores, gt = regression_input()
    evaluator = Evaluator(GRID)
    evaluator.update(gt, gt)
    assert evaluator.result()["miou"] == 1.0
    evaluator.reset()
    assert evaluator.samples == 0 and evaluator.result() == Evaluator(GRID).result()
    evaluator.update(scores, gt)
    assert evaluator.result() == DEFAULT_JSON


@pytest.mark.parametrize(
    "other",
    [
        dict(grid=EgoGrid.make((60, 30), 0.15)),
        dict(bands_m=(0, 10)),
        dict(thresholds_m=(1.0,)),
        dict(step_m=0.5),
        dict(threshold=0.3),
        dict(interpolation="10point"),
        dict(ap=False),
        dict(pred_instance_ids=True),
    ],
)
@pytest.mark.filterwarnings("ignore::sdprior.metrics.MetricWarning")  # pred_instance_ids alone: masks vs ids
def test_merge_refuses_evaluators_of_other_grids_or_options(other):
    options = {"grid": GRID, **other}
    with pytest.raises(ConfigError) as exc:
        Evaluator(GRID).merge(Evaluator(**options))
    assert "other" in one_line_message(exc)


# -- arguments and shapes ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "options, name",
    [
        (dict(bands_m=(10, 5)), "bands_m"),
        (dict(thresholds_m=(0, 1)), "thresholds_m"),
        (dict(step_m=-1), "step_m"),
        (dict(threshold=float("nan")), "threshold"),
        (dict(interpolation="11point"), "interpolation"),
    ],
)
def test_bad_options_raise_config_error_naming_the_parameter(options, name):
    with pytest.raises(ConfigError) as exc:
        Evaluator(GRID, **options)
    assert name in one_line_message(exc)


def test_grid_must_be_an_ego_grid_and_rasters_must_fit_it():
    scores, gt = regression_input()
    with pytest.raises(ConfigError) as exc:
        Evaluator((60, 30))
    assert "grid" in one_line_message(exc)
    for grid in (EgoGrid.make((120, 60), 0.3), EgoGrid.make((60, 30), 0.15)):
        with pytest.raises(ShapeMismatchError) as exc:
            Evaluator(grid).update(scores, gt)
        assert "100x200" in one_line_message(exc)
        with pytest.raises(ShapeMismatchError):
            evaluate(scores, gt, grid)
    with pytest.raises(ShapeMismatchError) as exc:
        evaluate(scores[:4], gt, GRID)
    assert "differ" in one_line_message(exc)


# -- reading rasters -----------------------------------------------------------------------------------
def test_load_rasters_memory_maps_npy_files(tmp_path):
    _, gt = regression_input()
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "one.npy", gt[0])
    loaded = load_rasters(tmp_path / "gt.npy")
    assert isinstance(loaded, np.memmap) and loaded.shape == gt.shape
    np.testing.assert_array_equal(loaded, gt)
    assert load_rasters(tmp_path / "one.npy").shape == (1, *gt.shape[1:])  # one (C, H, W) sample


def test_load_rasters_reads_npz_archives_by_array_name_or_their_only_array(tmp_path):
    scores, gt = regression_input()
    np.savez(tmp_path / "one.npz", anything=gt)
    np.savez_compressed(tmp_path / "both.npz", gt=gt, pred=scores)
    with (tmp_path / "named.dat").open("wb") as f:  # the content tells the format, not the name
        np.save(f, gt)
    np.testing.assert_array_equal(load_rasters(tmp_path / "one.npz"), gt)
    np.testing.assert_array_equal(load_rasters(tmp_path / "both.npz", "pred"), scores)
    np.testing.assert_array_equal(load_rasters(tmp_path / "both.npz"), gt)
    np.testing.assert_array_equal(load_rasters(tmp_path / "named.dat"), gt)


def test_load_rasters_errors_are_one_line(tmp_path):
    _, gt = regression_input()
    cases = {
        "missing.npy": "not found",
        "text.npy": "is not a .npy array (it is a text file starting 'not an array')",
        "table.csv": "is not a .npy array (it is a text file starting 'a,b')",
        "arch.npz": "no array 'gt' in this .npz archive (it has a, b)",
        "flat.npy": "(N, C, H, W)",
    }
    (tmp_path / "text.npy").write_text("not an array")
    (tmp_path / "table.csv").write_text("a,b\n1,2\n")
    np.savez(tmp_path / "arch.npz", a=gt, b=gt)
    np.save(tmp_path / "flat.npy", np.zeros((7, 100)))
    for name, fragment in cases.items():
        with pytest.raises(InputFileError) as exc:
            load_rasters(tmp_path / name)
        assert fragment in one_line_message(exc)


def test_cache_rasters_read_samples_and_slices(tmp_path):
    """CacheRasters over anything indexable like CacheDataset (len(), ds[i][name])."""
    _, gt = regression_input()
    dataset = [{"gt": sample, "sd": sample[:1]} for sample in gt]
    rasters = CacheRasters(dataset, "gt", tmp_path)  # type: ignore[arg-type]
    assert rasters.shape == gt.shape and rasters.ndim == 4 and rasters.dtype == gt.dtype and len(rasters) == 5
    np.testing.assert_array_equal(rasters[1:4], gt[1:4])
    np.testing.assert_array_equal(rasters[-1], gt[-1])
    np.testing.assert_array_equal(rasters[::2], gt[::2])
    assert evaluate(rasters, rasters, GRID, batch_size=2)["miou"] == 1.0
    with pytest.raises(InputFileError) as exc:
        CacheRasters([], "gt", tmp_path)  # type: ignore[arg-type]
    assert "no samples" in one_line_message(exc)


# -- imports -------------------------------------------------------------------------------------------
def test_importing_the_metrics_loads_neither_opencv_nor_tqdm_nor_torch():
    code = (
        "import sys, sdprior.metrics; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'cv2', 'tqdm', 'torch', 'pyarrow', 'geopandas'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
