"""``sdprior align`` end to end on the real fixtures (PIT SD map vs the AV2 Pittsburgh log map)."""

from __future__ import annotations

import json

import cv2
import pytest
from conftest import ALIGN_REPORT_KEYS, AV2_LOG, AV2_SD, BOSTON_MAP, assert_no_leftovers, assert_one_line_error, run_cli

from sdprior.store import load_sdmap


@pytest.fixture(scope="module")
def pit_store(tmp_path_factory):
    from sdprior.osm.extract import extract_store

    out = tmp_path_factory.mktemp("pit-cli") / "PIT.parquet"
    extract_store(city="PIT", osm=AV2_SD / "PIT.geojson", out=out)
    return out


def test_json_report_keys_and_pit_figures(pit_store, capsys):
    code, out, err = run_cli(capsys, "align", "--sdmap", pit_store, "--hdmap", AV2_LOG, "--fit", "rigid", "--json")
    assert code == 0, err
    report = json.loads(out)
    assert set(report) == ALIGN_REPORT_KEYS
    assert set(report["transform"]) == {"tx_m", "ty_m", "rotation_deg", "scale", "pivot", "matrix"}
    assert set(report["icp"]) == {"iterations", "converged", "inliers", "last_step_m"}
    for phase in ("before", "after"):
        assert set(report["stats"][phase]) == {"lanes", "road_centre", "hd_to_sd"}
        for stats in report["stats"][phase].values():
            assert set(stats) == {"count", "median_m", "p90_m", "mean_m", "within_1m", "within_2m"}
    assert set(report["histogram"]) == {"edges_m", "before", "after"}
    assert {"row", "col", "box", "count", "before_median_m", "before_p90_m", "after_median_m"} <= set(report["grid"][0])
    before = report["stats"]["before"]
    # the data README: OSM centre lines lie a median 2.17 m from this log's lane centres (HD -> SD);
    # SD points sit about half a lane (1-2 m) from the nearest lane centre
    assert round(before["hd_to_sd"]["median_m"], 2) == 2.17
    assert round(before["lanes"]["median_m"], 2) == 1.32 and round(before["road_centre"]["median_m"], 2) == 0.91
    assert report["stats"]["after"]["lanes"]["median_m"] < before["lanes"]["median_m"]
    assert report["sdmap"]["city"] == "PIT" and report["hdmap"]["city"] == "PIT"
    assert report["settings"] == {
        "spacing_m": 1.0,
        "margin_m": 3.0,
        "reach_m": 10.0,
        "max_distance_m": 8.0,
        "robust": "trimmed",
        "trim": 0.8,
        "huber_m": 1.0,
    }


def test_apply_and_png(pit_store, tmp_path, capsys):
    out, png = tmp_path / "aligned.parquet", tmp_path / "align.png"
    code, text, err = run_cli(
        capsys,
        "align",
        "--sdmap",
        pit_store,
        "--hdmap",
        AV2_LOG,
        "--fit",
        "translation",
        "--reference",
        "road_centre",
        "--apply",
        out,
        "--png",
        png,
    )
    assert code == 0, err
    assert "median" in text and "tx" in text and f"wrote corrected store: {out}" in text
    assert f"wrote image: {png}" in text
    image = cv2.imread(str(png))
    assert image is not None and image.shape[1] > image.shape[0]  # two panels side by side
    meta = load_sdmap(out).metadata["alignment"]
    assert meta["fit"] == "translation" and meta["reference"] == "road_centre"
    assert set(meta["transform"]) >= {"tx_m", "ty_m", "rotation_deg", "scale"}
    assert meta["source_store"] == str(pit_store)
    assert_no_leftovers(tmp_path)


@pytest.mark.parametrize(
    "extra, fragments",
    [
        (["--apply", "x.parquet"], ["--apply needs a fit"]),
        (["--fit", "rigid", "--trim", "1.5"], ["--trim must be in (0, 1]", "1.5"]),
        (["--spacing", "0"], ["--spacing must be a positive number"]),
        (["--margin", "-1"], ["--margin must be a non-negative number"]),
        (["--reach", "-1"], ["--reach must be a non-negative number"]),
        (["--fit", "rigid", "--huber", "-1"], ["--huber must be a non-negative number"]),
        (["--max-distance", "nan"], ["--max-distance must be a non-negative number"]),
    ],
)
def test_option_errors(pit_store, tmp_path, capsys, extra, fragments):
    extra = [str(tmp_path / e) if e.endswith(".parquet") else e for e in extra]
    status, _, err = run_cli(capsys, "align", "--sdmap", pit_store, "--hdmap", AV2_LOG, *extra)
    assert_one_line_error(status, err, *fragments)
    assert_no_leftovers(tmp_path, "x.parquet")


def test_input_errors(pit_store, tmp_path, capsys):
    status, _, err = run_cli(capsys, "align", "--sdmap", pit_store, "--hdmap", tmp_path / "missing.json")
    assert_one_line_error(status, err, "HD map not found")
    boston = BOSTON_MAP
    status, _, err = run_cli(capsys, "align", "--sdmap", pit_store, "--hdmap", boston)
    assert_one_line_error(status, err, "'PIT' but the HD map is of 'boston-seaport'")
    status, _, err = run_cli(capsys, "align", "--sdmap", tmp_path / "none.parquet", "--hdmap", AV2_LOG)
    assert_one_line_error(status, err, "store not found")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    status, _, err = run_cli(capsys, "align", "--sdmap", pit_store, "--hdmap", bad)
    assert_one_line_error(status, err, "not valid JSON")
    other = tmp_path / "other.json"
    other.write_text('{"token": "abc", "scene": []}')
    status, _, err = run_cli(capsys, "align", "--sdmap", pit_store, "--hdmap", other)
    assert_one_line_error(status, err, "other.json: not an HD map")
