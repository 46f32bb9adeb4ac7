"""``evaluate_vectors(..., workers=N)`` / ``sdprior eval-vectors --workers N``: the same result as one process,
bit for bit, under every protocol (on real AV2 ground truth with the benchmark's seeded noisy predictions),
and one-line errors for a bad count."""

from __future__ import annotations

import importlib.util
import json
import warnings

import pytest
from conftest import REPO

from cli.sdprior import main
from sdprior.errors import ConfigError
from sdprior.metrics.vector_eval import PROTOCOLS, evaluate_vectors
from sdprior.vectors import write_vectors


@pytest.fixture(scope="module")
def frames():
    """Every 60th pose of the benchmark's log (44 samples: three chunks of P-MapNet's 16 frames)."""
    spec = importlib.util.spec_from_file_location("vector_eval_benchmark", REPO / "benchmarks" / "vector_eval.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    gt = bench.ground_truth(60, 0)
    pred, _ = bench.predictions(gt, 0)
    return pred, gt


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_workers_give_the_result_of_one_process(frames, protocol):
    pred, gt = frames
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = evaluate_vectors(pred, gt, protocol)
        two = evaluate_vectors(pred, gt, protocol, workers=2)
    assert one["samples"] == 44 and 0.3 < one["map"] < 0.9
    assert two == one


def test_a_bad_worker_count_is_refused(frames, tmp_path, capsys):
    pred, gt = frames
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ConfigError, match="workers"):
            evaluate_vectors(pred, gt, "pmapnet", workers=bad)
    files = [str(write_vectors(tmp_path / "pred.parquet", pred)), str(write_vectors(tmp_path / "gt.parquet", gt))]
    for bad in ("0", "two"):
        assert main(["eval-vectors", *files, "--workers", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("sdprior: error: ") and err.count("\n") == 1 and "--workers" in err, err
    assert main(["eval-vectors", *files, "--protocol", "pmapnet", "--workers", "2", "--json", "--quiet"]) == 0
    with_workers = json.loads(capsys.readouterr().out)
    assert main(["eval-vectors", *files, "--protocol", "pmapnet", "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out) == with_workers
