"""``sdprior align`` end to end on the real fixtures (PIT SD map vs the AV2 Pittsburgh log map)."""

from __future__ import annotations

import json

import pytest
from conftest import AV2_LOG, AV2_SD, NUSCENES_ROOT

from cli.sdprior import main
from sdprior.store import load_sdmap


@pytest.fixture(scope="module")
def pit_store(tmp_path_factory):
    from sdprior.osm.extract import extract

    out = tmp_path_factory.mktemp("pit-cli") / "PIT.parquet"
    extract(city="PIT", osm=AV2_SD / "PIT.geojson", out=out)
    return out


def _run(capsys, *argv):
    code = main(["align", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_json_report_keys_and_pit_figures(pit_store, capsys):
    code, out, err = _run(capsys, "--sdmap", pit_store, "--hdmap", AV2_LOG, "--fit", "rigid", "--json")
    assert code == 0, err
    report = json.loads(out)
    assert set(report) == {
        "fit",
        "reference",
        "transform",
        "icp",
        "stats",
        "histogram",
        "grid",
        "settings",
        "hdmap",
        "sdmap",
        "seconds",
    }
    assert set(report["transform"]) == {"tx_m", "ty_m", "rotation_deg", "scale", "pivot", "matrix"}
    assert set(report["icp"]) == {"iterations", "converged", "inliers", "last_step_m"}
    for phase in ("before", "after"):
        assert set(report["stats"][phase]) == {"lanes", "road_centre", "hd_to_sd"}
        for stats in report["stats"][phase].values():
            assert set(stats) == {"count", "median_m", "p90_m", "mean_m", "within_1m", "within_2m"}
    assert set(report["histogram"]) == {"edges_m", "before", "after"}
    assert {"row", "col", "box", "count", "before_median_m", "before_p90_m", "after_median_m"} <= set(report["grid"][0])
    before = report["stats"]["before"]
    # the data README: OSM centre lines lie a median 2.2 m from this log's lane centres (HD -> SD);
    # SD points sit about half a lane (1-2 m) from the nearest lane centre
    assert 1.9 < before["hd_to_sd"]["median_m"] < 2.5
    assert 1.0 < before["lanes"]["median_m"] < 2.0
    assert report["stats"]["after"]["lanes"]["median_m"] < before["lanes"]["median_m"]
    assert report["sdmap"]["city"] == "PIT" and report["hdmap"]["city"] == "PIT"


def test_apply_and_png(pit_store, tmp_path, capsys):
    out, png = tmp_path / "aligned.parquet", tmp_path / "align.png"
    code, text, err = _run(
        capsys,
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
    assert png.stat().st_size > 0
    meta = load_sdmap(out).metadata["alignment"]
    assert meta["fit"] == "translation" and meta["reference"] == "road_centre"
    assert set(meta["transform"]) >= {"tx_m", "ty_m", "rotation_deg", "scale"}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--apply", "x.parquet"], "--apply needs a fit"),
        (["--fit", "rigid", "--trim", "1.5"], "trim must be in"),
    ],
)
def test_option_errors(pit_store, tmp_path, capsys, extra, message):
    extra = [str(tmp_path / e) if e.endswith(".parquet") else e for e in extra]
    code, _, err = _run(capsys, "--sdmap", pit_store, "--hdmap", AV2_LOG, *extra)
    assert code == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err


def test_input_errors(pit_store, tmp_path, capsys):
    code, _, err = _run(capsys, "--sdmap", pit_store, "--hdmap", tmp_path / "missing.json")
    assert code == 2 and "HD map not found" in err
    code, _, err = _run(
        capsys, "--sdmap", pit_store, "--hdmap", NUSCENES_ROOT / "maps" / "expansion" / "boston-seaport.json"
    )
    assert code == 2 and "'PIT' but the HD map is of 'boston-seaport'" in err
    code, _, err = _run(capsys, "--sdmap", tmp_path / "none.parquet", "--hdmap", AV2_LOG)
    assert code == 2 and "store not found" in err
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    code, _, err = _run(capsys, "--sdmap", pit_store, "--hdmap", bad)
    assert code == 2 and "not valid JSON" in err and err.count("\n") == 1
