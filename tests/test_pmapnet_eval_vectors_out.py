"""``pmapnet eval --vectors --vectors-out FILE``: the vectors scored are written, and scoring that file
with ``sdprior eval-vectors`` under the same protocol gives the same AP (so it can be scored under another
protocol without running the model again)."""

from __future__ import annotations

import json

import geopandas as gpd
import pytest
from conftest import run_pmapnet
from test_pmapnet_vectorize import LOOSE, vector_run  # noqa: F401  (a fixture: a tiny 2-step run)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_vectors_out_writes_the_scored_vectors_and_sdprior_scores_them_the_same(vector_run, caches, capsys, tmp_path):  # noqa: F811
    from cli.sdprior import main as sdprior_main
    from sdprior.cache import CacheDataset
    from sdprior.vectors import cache_gt_vectors, write_vectors

    out = tmp_path / "scored.parquet"
    argv = ["eval", "--run", vector_run, "--cache", caches.val, "--device", "cpu", "--fps-runs", "0", "--no-ap"]
    status, stdout, err = run_pmapnet(capsys, *argv, "--vectors", "--vectors-out", out, "--json", *LOOSE)
    assert status == 0, err
    vector = json.loads(stdout)["vector"]
    assert vector["file"] == str(out)
    frame = gpd.read_parquet(out)
    assert {"sample_id", "class", "score", "geometry"} <= set(frame.columns)
    gt = tmp_path / "gt.parquet"
    cache = CacheDataset(caches.val, arrays=[])
    write_vectors(gt, cache_gt_vectors(cache, cache.grid))
    assert sdprior_main(["eval-vectors", str(out), str(gt), "--protocol", "maptr", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["ap"] == vector["ap"] and again["map"] == vector["map"]


def test_vectors_out_without_vectors_or_into_a_missing_directory_is_one_line(vector_run, caches, capsys, tmp_path):  # noqa: F811
    argv = ["eval", "--run", vector_run, "--cache", caches.val, "--device", "cpu", "--fps-runs", "0", "--no-ap"]
    status, _, err = run_pmapnet(capsys, *argv, "--vectors-out", tmp_path / "v.parquet")
    assert status == 2 and err.count("\n") == 1 and "--vectors" in err
    status, _, err = run_pmapnet(capsys, *argv, "--vectors", "--vectors-out", tmp_path / "no" / "v.parquet")
    assert status == 2 and err.count("\n") == 1 and "does not exist" in err
    assert not (tmp_path / "no").exists()
