"""Bad input to `sdprior extract`: a one-line error, exit status 2, no traceback, no output file."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import BOSTON_PBF, REPO, assert_no_leftovers, assert_one_line_error, run_cli


def assert_clean_failure(status, err, out_file, *fragments):
    """One-line error, exit 2, and neither the output nor a temporary file beside it."""
    assert_one_line_error(status, err, *fragments)
    assert_no_leftovers(out_file.parent, out_file.name)


@pytest.fixture
def out(tmp_path):
    return tmp_path / "store.parquet"


def test_missing_file(capsys, out):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--osm", "nope.osm.pbf", "--out", str(out))
    assert_clean_failure(status, err, out, "not found")


def test_unknown_extension(capsys, tmp_path, out):
    path = tmp_path / "roads.txt"
    path.write_text("hello")
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--osm", str(path), "--out", str(out))
    assert_clean_failure(status, err, out, "unknown file type", ".osm.pbf")


def test_truncated_pbf(capsys, tmp_path, out):
    path = tmp_path / "cut.osm.pbf"
    path.write_bytes(BOSTON_PBF.read_bytes()[: BOSTON_PBF.stat().st_size // 2])
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--osm", str(path), "--out", str(out))
    assert_clean_failure(status, err, out, "cannot read cut.osm.pbf")


def test_garbage_pbf(capsys, tmp_path, out):
    path = tmp_path / "garbage.osm.pbf"
    path.write_bytes(os.urandom(4096))
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--osm", str(path), "--out", str(out))
    assert_clean_failure(status, err, out, "cannot read garbage.osm.pbf")


def test_out_of_range_coordinates_in_osm(capsys, tmp_path, out):
    path = tmp_path / "bad.osm"
    path.write_text(
        '<?xml version="1.0"?><osm version="0.6"><node id="1" version="1" lat="95.0" lon="-71.04"/>'
        '<node id="2" version="1" lat="42.34" lon="-71.05"/><way id="3" version="1"><nd ref="1"/><nd ref="2"/>'
        '<tag k="highway" v="primary"/></way></osm>'
    )
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--osm", str(path), "--out", str(out))
    assert_clean_failure(status, err, out, "out of range")


def test_out_of_range_coordinates_in_geojson(capsys, tmp_path, out):
    path = tmp_path / "bad.geojson"
    path.write_text(
        '{"type":"FeatureCollection","features":[{"type":"Feature","properties":{},'
        '"geometry":{"type":"LineString","coordinates":[[500000,4000000],[500100,4000100]]}}]}'
    )
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--osm", str(path), "--out", str(out))
    assert_clean_failure(status, err, out, "out of range")


def test_no_ways_inside_the_city(capsys, out):
    status, _, err = run_cli(
        capsys, "extract", "--city", "singapore-onenorth", "--osm", str(BOSTON_PBF), "--out", str(out)
    )
    assert_clean_failure(status, err, out, "singapore-onenorth")


def test_other_city_without_osm_says_where_files_come_from(capsys, out):
    status, _, err = run_cli(capsys, "extract", "--city", "singapore-queenstown", "--out", str(out))
    assert_clean_failure(status, err, out, "Geofabrik", "Overpass")


def test_unknown_city_suggests(capsys, out):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seeport", "--out", str(out))
    assert_clean_failure(status, err, out, "unknown city", "boston-seaport")


def test_unknown_preset(capsys, out):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--preset", "roads", "--out", str(out))
    assert_clean_failure(status, err, out, "unknown preset", "osm-roads")


def test_unknown_category(capsys, out):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--include", "motorwey", "--out", str(out))
    assert_clean_failure(status, err, out, "unknown highway category", "motorway")


def test_bad_margin_names_the_flag(capsys, out):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--margin", "-5", "--out", out)
    assert_clean_failure(status, err, out, "--margin must be a non-negative number", "-5")


def test_empty_selection(capsys, out):
    status, _, err = run_cli(
        capsys, "extract", "--city", "boston-seaport", "--exclude", "road,link,special", "--out", out
    )
    assert_clean_failure(status, err, out, "the category selection is empty")


def test_unwritable_output(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    target = locked / "s.parquet"
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running with permissions that ignore directory modes")
        status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--out", str(target))
        assert_clean_failure(status, err, target, "cannot write")
    finally:
        locked.chmod(0o700)


def test_output_under_a_file(capsys, tmp_path):
    """Works as root too: a path whose parent is a regular file cannot be created."""
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    target = blocker / "s.parquet"
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--out", str(target))
    assert_one_line_error(status, err, "cannot write")
    assert not target.exists() and blocker.read_text() == "x"


def test_output_is_a_directory(capsys, tmp_path):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--out", str(tmp_path))
    assert_one_line_error(status, err, "is a directory")
    assert_no_leftovers(tmp_path)


def test_console_script_end_to_end(tmp_path):
    """The installed `sdprior` command: success line, then a clean failure."""
    exe = [sys.executable, "-m", "cli.sdprior"]
    ok = subprocess.run(
        exe + ["extract", "--city", "boston", "--out", str(tmp_path / "b.parquet")],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout == (
        "boston-seaport: 372 ways, 34.47 km (pmapnet; frame topocentric) from boston-seaport.osm.pbf -> "
        f"{tmp_path / 'b.parquet'}\n"
    )
    info = subprocess.run(
        exe + ["info", str(tmp_path / "b.parquet"), "--json"], capture_output=True, text=True, cwd=REPO
    )
    summary = json.loads(info.stdout)
    assert info.returncode == 0 and summary["ways"] == 372 and summary["km"] == pytest.approx(34.471, abs=5e-4)
    text = subprocess.run(exe + ["info", str(tmp_path / "b.parquet")], capture_output=True, text=True, cwd=REPO)
    assert text.returncode == 0 and text.stdout.startswith(f"{tmp_path / 'b.parquet'}: 372 ways, 34.47 km\n")
    assert "    secondary         182" in text.stdout
    bad = subprocess.run(exe + ["info", str(tmp_path / "missing.parquet")], capture_output=True, text=True, cwd=REPO)
    assert_one_line_error(bad.returncode, bad.stderr, "SD-map store not found")


def test_cities_command(capsys, tmp_path):
    status, out, _ = run_cli(capsys, "cities", "--json")
    cities = {c["name"]: c for c in json.loads(out)}
    assert status == 0 and set(cities) >= {"boston-seaport", "PIT"}
    assert cities["PIT"]["default_frame"] == "utm-offset" and cities["PIT"]["utm_zone"] == 17
    status, out, _ = run_cli(capsys, "cities")
    assert status == 0 and out.splitlines()[0].startswith("name") and "boston-seaport" in out
    bad = tmp_path / "c.toml"
    bad.write_text('[[city]]\nname = "x"\n')
    status, _, err = run_cli(capsys, "cities", "--cities", str(bad))
    assert_one_line_error(status, err, "origin")
