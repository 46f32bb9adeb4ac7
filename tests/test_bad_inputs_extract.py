"""Bad input to `sdprior extract`, `info`, `cities` and the city -> store routing (`rasterize --city`).

One table: each case builds its inputs in ``tmp_path/in`` (and its data directory ``tmp_path/data``), runs
the command, and checks the promised failure: exit status 2, exactly one stderr line ``sdprior: error:
...`` holding the fragments, no traceback, nothing written to ``tmp_path/out`` (no file, no hidden
temporary), the data directory and the inputs unchanged. The kill and concurrency cases prepare their
state with real ``sdprior`` processes.
"""

from __future__ import annotations

import dataclasses
import gzip
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import AV2_SD, BOSTON_PBF, REPO, assert_no_leftovers, assert_one_line_error, run_cli

SDPRIOR = [sys.executable, "-m", "cli.sdprior"]


@dataclasses.dataclass(frozen=True)
class Case:
    """``argv(tmp)``: the command line, after preparing its inputs under ``tmp``; ``fragments``: text
    the error line must contain (``{tmp}`` is replaced by the case's directory)."""

    id: str
    argv: Callable[[Path], list[object]]
    fragments: tuple[str, ...]


def out(tmp: Path, name: str = "s.parquet") -> Path:
    return tmp / "out" / name


def source(tmp: Path, name: str, text: str | bytes) -> Path:
    path = tmp / "in" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def extract(*flags: object, city: str = "boston-seaport") -> Callable[[Path], list[object]]:
    """An extract command line writing to ``out/s.parquet`` (flags may be callables of ``tmp``)."""
    return lambda tmp: ["extract", "--city", city, *[f(tmp) if callable(f) else f for f in flags], "--out", out(tmp)]


def geoparquet(tmp: Path, name: str, geometry: str, crs: str = "EPSG:4326") -> Path:
    import geopandas as gpd
    import shapely

    shape = shapely.Point(0, 0) if geometry == "point" else shapely.LineString([(0, 0), (1, 1)])
    path = tmp / "in" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    gpd.GeoDataFrame({"a": [1]}, geometry=[shape], crs=crs).to_parquet(path)
    return path


def plain_parquet(tmp: Path) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp / "in" / "table.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table({"x": [1, 2], "y": [3, 4]}), path)
    return path


def a_store(tmp: Path, name: str = "pit.parquet", *flags: str) -> Path:
    """A real PIT store extracted from the AV2 GeoJSON into ``tmp/in``."""
    path = tmp / "in" / name
    status = _main("extract", "--city", "PIT", "--osm", AV2_SD / "PIT.geojson", *flags, "--out", path)
    assert status == 0
    return path


def _main(*argv: object) -> int:
    from cli.sdprior import main

    return main([str(a) for a in argv])


def env(tmp: Path) -> dict[str, str]:
    return {**os.environ, "SDPRIOR_DATA_DIR": str(tmp / "data"), "PYTHONPATH": str(REPO)}


def killed_extract_then(*argv: object) -> Callable[[Path], list[object]]:
    """A real ``sdprior extract --out out/s.parquet`` killed (SIGKILL) while it writes the store, then
    ``argv``: what the killed run left must be gone after it, whatever its outcome."""

    def prepare(tmp: Path) -> list[object]:
        target = out(tmp)
        code = (
            "import os, signal, sys, geopandas\n"
            "write = geopandas.GeoDataFrame.to_parquet\n"
            "def die(self, path, **kw):\n"
            "    write(self, path, **kw); os.kill(os.getpid(), signal.SIGKILL)\n"
            "geopandas.GeoDataFrame.to_parquet = die\n"
            "from cli.sdprior import main\n"
            "sys.exit(main(sys.argv[1:]))\n"
        )
        done = subprocess.run(
            [sys.executable, "-c", code, "extract", "--city", "boston", "--out", str(target)],
            cwd=REPO,
            env=env(tmp),
            capture_output=True,
        )
        assert done.returncode == -signal.SIGKILL, done.stderr
        left = [p.name for p in target.parent.iterdir()]
        assert left and all(name.startswith(".s.parquet.") for name in left), left  # a staging directory
        return [a(tmp) if callable(a) else a for a in argv]

    return prepare


def concurrent_extracts_then(*argv: object) -> Callable[[Path], list[object]]:
    """Two real ``sdprior extract`` runs of PIT at once, with different non-default options, into the
    data directory; then ``argv``."""

    def prepare(tmp: Path) -> list[object]:
        runs = [
            subprocess.Popen(
                [*SDPRIOR, "extract", "--city", "PIT", "--osm", str(AV2_SD / "PIT.geojson"), *flags],
                cwd=REPO,
                env=env(tmp),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
            for flags in (["--include-service"], ["--margin", "100"])
        ]
        for run in runs:
            _, stderr = run.communicate(timeout=120)
            assert run.returncode == 0, stderr
        stores = sorted(p.name for p in (tmp / "data" / "sdmaps").iterdir())
        assert len(stores) == 2 and all(s.startswith("PIT-") for s in stores), stores
        return [a(tmp) if callable(a) else a for a in argv]

    return prepare


def non_default_stores(*names_and_flags: tuple[str, tuple[str, ...]]) -> Callable[[Path], None]:
    def make(tmp: Path) -> None:
        for name, flags in names_and_flags:
            store = a_store(tmp, name, *flags)
            target = tmp / "data" / "sdmaps" / name
            target.parent.mkdir(parents=True, exist_ok=True)
            store.replace(target)

    return make


def with_setup(setup: Callable[[Path], None], argv: list[object]) -> Callable[[Path], list[object]]:
    def prepare(tmp: Path) -> list[object]:
        setup(tmp)
        return [a(tmp) if callable(a) else a for a in argv]

    return prepare


def cities_file(text: str, name: str = "c.toml") -> Callable[[Path], Path]:
    return lambda tmp: source(tmp, name, text)


POSE = ["--pose", "1470,211.5,19.2"]
OSM_XML = '<?xml version="1.0"?><osm version="0.6">{}</osm>'
WAY = '<way id="3" version="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="primary"/></way>'

CASES = [
    # -- extract: arguments -------------------------------------------------------------------------
    Case("extract-no-city", lambda tmp: ["extract", "--out", out(tmp)], ("required", "--city")),
    Case("extract-unknown-option", extract("--include-servce"), ("unrecognized", "--include-service")),
    Case("extract-unknown-city", extract(city="boston-seeport"), ("unknown city 'boston-seeport'", "boston-seaport")),
    Case("extract-unknown-preset", extract("--preset", "roads"), ("unknown preset 'roads'", "osm-roads")),
    Case("extract-include-bogus", extract("--include", "motorwey"), ("--include: unknown highway", "'motorway'")),
    Case("extract-exclude-bogus", extract("--exclude", "bogus"), ("--exclude: unknown highway category 'bogus'",)),
    Case("extract-empty-selection", extract("--exclude", "road,link,special"), ("category selection is empty",)),
    Case("extract-margin-negative", extract("--margin", "-5"), ("--margin must be a non-negative number", "-5")),
    Case("extract-margin-text", extract("--margin", "abc"), ("--margin must be a non-negative number", "'abc'")),
    Case("extract-margin-nan", extract("--margin", "nan"), ("--margin must be a non-negative number",)),
    Case("extract-frame-unknown", extract("--frame", "bad"), ("frame 'bad' is not available", "topocentric")),
    Case(
        "extract-frame-of-another-city",
        extract("--osm", AV2_SD / "PIT.geojson", "--frame", "topocentric", city="PIT"),
        ("frame 'topocentric' is not available for city 'PIT'", "utm-offset"),
    ),
    Case("extract-cities-missing", extract("--cities", "nope.toml"), ("cities file not found",)),
    Case(
        "extract-cities-no-origin",
        extract("--cities", cities_file('[[city]]\nname = "x"\n'), city="x"),
        ("c.toml: city #1 (x): 'origin' must be",),
    ),
    # -- extract: the source ------------------------------------------------------------------------
    Case("extract-osm-missing", extract("--osm", "nope.osm.pbf"), ("OSM file not found: nope.osm.pbf",)),
    Case(
        "extract-osm-unknown-type",
        extract("--osm", lambda tmp: source(tmp, "roads.txt", "hello")),
        ("roads.txt: unknown file type", ".osm.pbf"),
    ),
    Case(
        "extract-osm-directory",
        extract("--osm", lambda tmp: (tmp / "in").mkdir(parents=True) or tmp / "in"),
        ("is a directory; pass --osm FILE",),
    ),
    Case(
        "extract-osm-truncated",
        extract("--osm", lambda tmp: source(tmp, "cut.osm.pbf", BOSTON_PBF.read_bytes()[:20000])),
        ("cannot read cut.osm.pbf",),
    ),
    Case(
        "extract-osm-garbage",
        extract("--osm", lambda tmp: source(tmp, "garbage.osm.pbf", bytes(range(256)) * 16)),
        ("cannot read garbage.osm.pbf",),
    ),
    Case(
        "extract-osm-empty-file",
        extract("--osm", lambda tmp: source(tmp, "empty.osm.pbf", b"")),
        ("empty.osm.pbf",),
    ),
    Case(
        "extract-osm-out-of-range",
        extract(
            "--osm",
            lambda tmp: source(
                tmp,
                "bad.osm",
                OSM_XML.format(
                    '<node id="1" version="1" lat="95.0" lon="-71.04"/>'
                    '<node id="2" version="1" lat="42.34" lon="-71.05"/>' + WAY
                ),
            ),
        ),
        ("bad.osm: way 3 has node 1 with coordinates out of range",),
    ),
    Case(
        "extract-pbf-named-shp",
        extract("--osm", lambda tmp: source(tmp, "x.shp", BOSTON_PBF.read_bytes())),
        (
            "x.shp: this is an OSM PBF file (it starts with an OSMHeader block), not a shapefile",
            "rename it to x.osm.pbf",
        ),
    ),
    Case(
        "extract-osm-xml-named-geojson",
        extract("--osm", lambda tmp: source(tmp, "roads.geojson", OSM_XML.format(WAY))),
        ("roads.geojson: this is an OSM XML file", "not GeoJSON", "rename it to roads.osm "),
    ),
    Case(
        "extract-gzipped-osm-named-gpkg",
        extract("--osm", lambda tmp: source(tmp, "roads.osm.gpkg", gzip.compress(OSM_XML.format(WAY).encode()))),
        ("roads.osm.gpkg: this is a gzip-compressed OSM XML file, not a GeoPackage", "rename it to roads.osm.gz "),
    ),
    Case(
        "extract-geojson-projected-without-crs",
        extract(
            "--osm",
            lambda tmp: source(
                tmp,
                "utm.geojson",
                '{"type":"FeatureCollection","features":[{"type":"Feature","properties":{},'
                '"geometry":{"type":"LineString","coordinates":[[500000,4000000],[500100,4000100]]}}]}',
            ),
        ),
        ("utm.geojson: coordinates out of range for WGS84",),
    ),
    Case(
        "extract-geojson-points",
        extract(
            "--osm",
            lambda tmp: source(
                tmp,
                "pts.geojson",
                '{"type":"FeatureCollection","features":[{"type":"Feature","properties":{"highway":"primary"},'
                '"geometry":{"type":"Point","coordinates":[-71.04,42.34]}}]}',
            ),
        ),
        ("pts.geojson: no line among its 1 features (Point)",),
    ),
    Case(
        "extract-geojson-not-json",
        extract("--osm", lambda tmp: source(tmp, "broken.geojson", "{not json")),
        ("cannot read broken.geojson",),
    ),
    Case(
        "extract-source-of-another-city",
        extract("--osm", BOSTON_PBF, city="PIT"),
        ("boston-seaport.osm.pbf does not cover PIT", "lat 42.3372..42.3567", "714 km", "50 km of PIT's origin"),
    ),
    Case(
        "extract-source-of-another-continent",
        extract("--osm", BOSTON_PBF, city="singapore-onenorth"),
        ("does not cover singapore-onenorth", "15142 km from singapore-onenorth's extent + 250 m margin"),
    ),
    Case(
        "extract-source-beside-a-user-city",
        extract(
            "--osm",
            BOSTON_PBF,
            "--cities",
            cities_file('[[city]]\nname = "dorchester"\norigin = [42.30, -71.06]\nextent = [2000, 2000]\n'),
            city="dorchester",
        ),
        ("does not cover dorchester", "from dorchester's extent + 250 m margin"),
    ),
    Case(
        "extract-no-source-for-the-city",
        extract(city="singapore-queenstown"),
        ("no OSM file given for 'singapore-queenstown'", "Geofabrik", "Overpass"),
    ),
    # -- extract: the output ------------------------------------------------------------------------
    Case(
        "extract-out-csv",
        lambda tmp: ["extract", "--city", "boston", "--out", out(tmp, "s.csv")],
        ("cannot write", "s.csv", "give a name ending in .parquet", "(not .csv)"),
    ),
    Case(
        "extract-out-is-the-input",
        lambda tmp: ["extract", "--city", "PIT", "--osm", a_store(tmp), "--out", a_store(tmp)],
        ("the SD-map store is the input --osm",),
    ),
    Case(
        "extract-out-is-a-directory",
        lambda tmp: ["extract", "--city", "boston", "--out", (tmp / "out").mkdir() or tmp / "out"],
        ("it is a directory",),
    ),
    Case(
        "extract-out-under-a-file",
        lambda tmp: ["extract", "--city", "boston", "--out", source(tmp, "blocker", "x") / "s.parquet"],
        ("cannot write", "blocker"),
    ),
    Case(
        "extract-after-a-killed-extract",
        killed_extract_then("extract", "--city", "PIT", "--osm", BOSTON_PBF, "--out", out),
        ("does not cover PIT",),
    ),
    # -- info -------------------------------------------------------------------------------------------
    Case("info-no-argument", lambda tmp: ["info"], ("required", "STORE")),
    Case("info-missing", lambda tmp: ["info", tmp / "none.parquet"], ("SD-map store not found",)),
    Case("info-directory", lambda tmp: ["info", tmp], ("is a directory, not an SD-map store",)),
    Case(
        "info-csv",
        lambda tmp: ["info", source(tmp, "poses.csv", "x,y,yaw\n1,2,3\n")],
        ("poses.csv: not a Parquet file, not an SD-map store", "sdprior extract --city NAME --osm FILE"),
    ),
    Case(
        "info-geojson",
        lambda tmp: ["info", AV2_SD / "PIT.geojson"],
        ("not a Parquet file", f"make one from it with 'sdprior extract --city NAME --osm {AV2_SD / 'PIT.geojson'}'"),
    ),
    Case(
        "info-plain-parquet",
        lambda tmp: ["info", plain_parquet(tmp)],
        ("a Parquet table (x, y) without geometry, not an SD-map store",),
    ),
    Case(
        "info-geoparquet-points",
        lambda tmp: ["info", geoparquet(tmp, "pts.parquet", "point")],
        ("GeoParquet file of Point geometries (a store holds lines), not an SD-map store",),
    ),
    Case(
        "info-geoparquet-foreign-lines",
        lambda tmp: ["info", geoparquet(tmp, "lines.parquet", "line")],
        ("GeoParquet file of LineString geometries without sdprior metadata", "sdprior extract --city NAME --osm"),
    ),
    Case(
        "info-truncated-store",
        lambda tmp: ["info", source(tmp, "cut.parquet", a_store(tmp).read_bytes()[:4000])],
        ("cut.parquet: a truncated Parquet file",),
    ),
    # -- cities -----------------------------------------------------------------------------------------
    Case("cities-missing-file", lambda tmp: ["cities", "--cities", tmp / "c.toml"], ("cities file not found",)),
    Case(
        "cities-bad-toml",
        lambda tmp: ["cities", "--cities", source(tmp, "c.toml", "[[city]\nname=")],
        ("cities file c.toml is not valid TOML",),
    ),
    Case(
        "cities-bad-extension",
        lambda tmp: ["cities", "--cities", source(tmp, "c.yaml", "city: x")],
        ("c.yaml: unknown extension (use .toml or .json)",),
    ),
    Case(
        "cities-taken-alias",
        lambda tmp: ["cities", "--cities", source(tmp, "c.toml", '[[city]]\nname = "boston"\norigin = [1, 2]\n')],
        ("'boston' is already used by 'boston-seaport'",),
    ),
    Case(
        "cities-utm-without-zone",
        lambda tmp: [
            "cities",
            "--cities",
            source(tmp, "c.toml", '[[city]]\nname = "x"\norigin = [1, 2]\nframe = "utm-offset"\n'),
        ],
        ("needs 'utm_zone'",),
    ),
    Case(
        "cities-origin-out-of-range",
        lambda tmp: ["cities", "--cities", source(tmp, "c.json", '[{"name": "x", "origin": [91, 2]}]')],
        ("origin 91.0, 2.0 is out of range",),
    ),
    # -- routing: rasterize --city / --sdmap ------------------------------------------------------------
    Case(
        "route-several-non-default-stores",
        with_setup(
            non_default_stores(
                ("PIT-0000aaaa.parquet", ("--include-service",)), ("PIT-0000bbbb.parquet", ("--margin", "9"))
            ),
            ["rasterize", "--city", "PIT", *POSE, "--out", lambda tmp: out(tmp, "r.npy")],
        ),
        (
            "2 stores of PIT in",
            "PIT-0000aaaa.parquet (--include-service), PIT-0000bbbb.parquet (--margin 9)",
            "give the one to use with --sdmap STORE",
        ),
    ),
    Case(
        "route-after-concurrent-extracts",
        concurrent_extracts_then("rasterize", "--city", "pit", *POSE, "--out", lambda tmp: out(tmp, "r.npy")),
        ("2 stores of PIT in", "(--include-service)", "(--margin 100)", "--sdmap STORE"),
    ),
    Case(
        "route-no-store",
        lambda tmp: ["rasterize", "--city", "PIT", *POSE, "--out", out(tmp, "r.npy")],
        (
            "no SD-map store of 'PIT' in {tmp}/data/sdmaps; build one there with 'sdprior extract --city PIT --osm FILE'",
        ),
    ),
    Case(
        "route-unknown-city",
        lambda tmp: ["rasterize", "--city", "atlantis", *POSE, "--out", out(tmp, "r.npy")],
        ("unknown city 'atlantis'",),
    ),
    Case(
        "route-sdmap-points",
        lambda tmp: ["rasterize", "--sdmap", geoparquet(tmp, "p.parquet", "point"), *POSE, "--out", out(tmp, "r.npy")],
        ("p.parquet: a GeoParquet file of Point geometries",),
    ),
    Case(
        "route-sdmap-foreign-lines",
        lambda tmp: ["rasterize", "--sdmap", geoparquet(tmp, "l.parquet", "line"), *POSE, "--out", out(tmp, "r.npy")],
        ("without sdprior metadata, not an SD-map store",),
    ),
    Case(
        "route-sdmap-missing",
        lambda tmp: ["rasterize", "--sdmap", tmp / "none.parquet", *POSE, "--out", out(tmp, "r.npy")],
        ("SD-map store not found",),
    ),
]


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root`` with its size and modification time."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path / "data"))
    argv = case.argv(tmp_path)
    capsys.readouterr()
    inputs, data = snapshot(tmp_path / "in"), snapshot(tmp_path / "data")
    status, stdout, err = run_cli(capsys, *argv)
    assert_one_line_error(status, err, *(f.format(tmp=tmp_path) for f in case.fragments))
    assert stdout == ""
    if (tmp_path / "out").is_dir():
        assert_no_leftovers(tmp_path / "out")
        assert list((tmp_path / "out").iterdir()) == []
    assert snapshot(tmp_path / "in") == inputs and snapshot(tmp_path / "data") == data
    for directory in (tmp_path / "data" / "sdmaps", tmp_path / "in"):
        if directory.is_dir():
            assert_no_leftovers(directory)


def test_the_number_of_cases():
    assert len(CASES) == len({c.id for c in CASES}) == 58


def test_a_pbf_named_shp_gives_one_stderr_line_in_a_real_process(tmp_path):
    """The content is sniffed before GDAL opens the file: no GDAL/pyogrio warning (its OSM driver would warn
    about the PBF's layers) reaches the real stderr, only the error line."""
    shp = source(tmp_path, "x.shp", BOSTON_PBF.read_bytes())
    argv = ["extract", "--city", "boston-seaport", "--osm", shp, "--out", out(tmp_path)]
    done = subprocess.run([*SDPRIOR, *map(str, argv)], cwd=REPO, env=env(tmp_path), capture_output=True, text=True)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [
        "sdprior: error: x.shp: this is an OSM PBF file (it starts with an OSMHeader block), not a shapefile; "
        "rename it to x.osm.pbf (OSM files are read by their extension: .osm.pbf, .pbf, .osm, .osm.bz2, .osm.gz, "
        ".osm.xml)"
    ]
    assert not (tmp_path / "out").exists() and not (tmp_path / "data").exists()


def test_a_rerun_after_a_killed_extract_writes_the_store_and_removes_what_the_killed_run_left(tmp_path):
    argv = killed_extract_then("extract", "--city", "boston", "--out", out)(tmp_path)
    done = subprocess.run([*SDPRIOR, *map(str, argv)], cwd=REPO, env=env(tmp_path), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["s.parquet"]
    assert done.stdout.splitlines()[0].endswith(f"-> {out(tmp_path)}")


def test_concurrent_extracts_into_one_store_both_succeed_and_leave_one_store(tmp_path):
    target = out(tmp_path)
    runs = [
        subprocess.Popen(
            [*SDPRIOR, "extract", "--city", "boston", "--out", str(target)],
            cwd=REPO,
            env=env(tmp_path),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    started = time.monotonic()
    for run in runs:
        _, stderr = run.communicate(timeout=120)
        assert run.returncode == 0, stderr
    assert time.monotonic() - started < 120
    assert [p.name for p in target.parent.iterdir()] == ["s.parquet"]
    from sdprior.store import load_sdmap

    assert len(load_sdmap(target)) == 372


def test_an_unwritable_output_directory(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running with permissions that ignore directory modes (root)")
        status, _, err = run_cli(capsys, "extract", "--city", "boston-seaport", "--out", locked / "s.parquet")
        assert_one_line_error(status, err, "cannot write", "is not writable")
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)
