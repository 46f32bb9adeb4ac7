"""Bad input to `sdprior extract`: a one-line error, exit status 2, no traceback, no output file."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import BOSTON_PBF, REPO

from cli.sdprior import main


def run_cli(capsys, *args):
    status = main(list(args))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_clean_failure(status, err, out_file, *fragments):
    assert status == 2
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith("sdprior: error: "), err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0]
    assert not out_file.exists()
    assert not [p for p in out_file.parent.iterdir() if p.name.startswith(f".{out_file.name}")]  # no temp left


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
    assert status == 2 and "cannot write" in err and err.count("\n") == 1 and not target.exists()


def test_output_is_a_directory(capsys, tmp_path):
    status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--out", str(tmp_path))
    assert status == 2 and "is a directory" in err and "Traceback" not in err


def test_console_script_end_to_end(tmp_path):
    """The installed `sdprior` command: success line, then a clean failure."""
    exe = [sys.executable, "-m", "cli.sdprior"]
    ok = subprocess.run(
        exe + ["extract", "--city", "boston", "--out", str(tmp_path / "b.parquet")],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert ok.returncode == 0 and "372 ways, 34.47 km" in ok.stdout
    info = subprocess.run(
        exe + ["info", str(tmp_path / "b.parquet"), "--json"], capture_output=True, text=True, cwd=REPO
    )
    assert info.returncode == 0 and '"ways": 372' in info.stdout
    bad = subprocess.run(exe + ["info", str(tmp_path / "missing.parquet")], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


def test_cities_command(capsys, tmp_path):
    status, out, _ = run_cli(capsys, "cities", "--json")
    import json

    assert status == 0 and {c["name"] for c in json.loads(out)} >= {"boston-seaport", "PIT"}
    bad = tmp_path / "c.toml"
    bad.write_text('[[city]]\nname = "x"\n')
    status, _, err = run_cli(capsys, "cities", "--cities", str(bad))
    assert status == 2 and "origin" in err
