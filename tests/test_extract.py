"""sdprior.extract on the embedded Boston data and the AV2 GeoJSONs: counts, coordinates, store format.

``extract`` is pure (an :class:`SDMap`, nothing written); ``extract_store`` writes the store as well.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import geopandas as gpd
import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from conftest import AV2_SD, BOSTON_PBF, BOSTON_SHP, REPO, one_line_message, run_cli
from test_cities import enu_reference

from sdprior.cities import get_city
from sdprior.errors import ConfigError, EmptyResultError, InputFileError
from sdprior.osm.categories import CATEGORY_OF
from sdprior.osm.extract import (
    data_dir_stores,
    default_store,
    describe_options,
    embedded_osm_path,
    extract,
    extract_store,
)
from sdprior.osm.osm_reader import sniff_osm_content
from sdprior.settings import COVERAGE_RADIUS_M, default_store_path
from sdprior.store import SDMap, load_sdmap, read_store_metadata, write_sdmap_store


def test_default_preset_on_boston(boston_store):
    sdmap = load_sdmap(boston_store)
    assert len(sdmap) == 372
    assert round(sdmap.gdf["length_m"].sum() / 1000, 3) == 34.471
    assert set(sdmap.gdf["category"]) == {"road", "link"}
    assert "motorway" not in set(sdmap.gdf["highway"])


def test_extract_writes_nothing_and_the_writer_writes_the_same_store(tmp_path, monkeypatch, boston_store):
    monkeypatch.chdir(tmp_path)
    stores = default_store_path("boston-seaport").parent
    before = sorted((p.name, p.stat().st_mtime_ns) for p in stores.iterdir()) if stores.is_dir() else []
    sdmap = extract("boston-seaport")
    assert isinstance(sdmap, SDMap) and sdmap.path is None and sdmap.sha256 is None
    after = sorted((p.name, p.stat().st_mtime_ns) for p in stores.iterdir()) if stores.is_dir() else []
    assert list(tmp_path.iterdir()) == [] and after == before
    assert len(sdmap) == 372 and round(float(sdmap.column("length_m").sum()) / 1000, 3) == 34.471
    written = write_sdmap_store(sdmap, tmp_path / "w.parquet")
    assert written.path == tmp_path / "w.parquet" and len(written.sha256) == 64
    ours, reference = pq.read_table(written.path), pq.read_table(boston_store)
    assert ours.equals(reference)  # same rows and columns as the store extract_store wrote
    meta, ref_meta = read_store_metadata(written.path), read_store_metadata(boston_store)
    assert {k: v for k, v in meta.items() if k != "created"} == {k: v for k, v in ref_meta.items() if k != "created"}
    assert set(ours.schema.metadata) == set(reference.schema.metadata)  # geo, pandas, sdprior, PANDAS_ATTRS


def test_include_service_on_boston():
    sdmap = extract("boston-seaport", include_service=True)
    assert len(sdmap) == 766
    assert round(float(sdmap.column("length_m").sum()) / 1000, 2) == 69.81
    assert (sdmap.column("category") == "service").sum() == 394


def test_reproduces_pmapnet_topocentric_coordinates_to_a_centimetre(boston_sdmap):
    """The shapefile P-MapNet projects, ENU at the origin: our store lands within 1 cm of it."""
    city = get_city("boston-seaport")
    shp = gpd.read_file(BOSTON_SHP).set_index("osm_id")
    worst = 0.0
    for osm_id, geom in zip(boston_sdmap.gdf["osm_id"], boston_sdmap.gdf.geometry):
        lonlat = shapely.get_coordinates(shp.loc[osm_id, "geometry"])
        east, north = enu_reference(lonlat[:, 1], lonlat[:, 0], city.origin_lat, city.origin_lon)
        ours = shapely.get_coordinates(geom)
        assert ours.shape == lonlat.shape
        worst = max(worst, float(np.abs(ours - np.column_stack([east, north])).max()))
    assert worst < 0.01


def test_shapefile_and_pbf_give_the_same_store(boston_sdmap):
    gdf = extract("boston-seaport", osm=BOSTON_SHP).gdf
    assert len(gdf) == 372
    assert gdf["length_m"].sum() == pytest.approx(boston_sdmap.gdf["length_m"].sum(), rel=1e-6)
    assert sorted(gdf["osm_id"]) == sorted(boston_sdmap.gdf["osm_id"])


def test_pit_geojson_lands_on_av2_city_coordinates(tmp_path):
    """Undo the WGS84 export the way the AV2 devkit defines city coordinates: UTM 17N minus the origin."""
    import pyproj

    gdf = extract_store("PIT", osm=AV2_SD / "PIT.geojson", out=tmp_path / "pit.parquet").gdf
    source = gpd.read_file(AV2_SD / "PIT.geojson")
    assert len(gdf) == len(source) and gdf["osm_id"].isna().all() and set(gdf["category"]) == {"road"}
    utm = pyproj.Proj(proj="utm", zone=17, ellps="WGS84", datum="WGS84", units="m")
    e0, n0 = utm(get_city("PIT").origin_lon, get_city("PIT").origin_lat)
    lonlat = shapely.get_coordinates(source.geometry.values)
    e, n = utm(lonlat[:, 0], lonlat[:, 1])
    ours = shapely.get_coordinates(gdf.geometry.values)
    assert np.abs(ours - np.column_stack([e - e0, n - n0])).max() < 0.01
    assert read_store_metadata(tmp_path / "pit.parquet")["clip_bounds"] is None  # AV2: no known extent


def test_store_columns_crs_and_metadata(boston_store):
    schema = pq.read_schema(boston_store)
    for column in (
        "osm_id",
        "highway",
        "category",
        "name",
        "oneway",
        "lanes",
        "layer",
        "bridge",
        "tunnel",
        "length_m",
        "geometry",
    ):
        assert column in schema.names
    assert schema.field("osm_id").type == "int64"
    assert b"geo" in schema.metadata  # GeoParquet
    gdf = gpd.read_parquet(boston_store)
    assert gdf.crs.equals(get_city("boston-seaport").crs())
    meta = read_store_metadata(boston_store)
    assert meta["city"] == "boston-seaport" and meta["dataset"] == "nuscenes" and meta["frame"] == "topocentric"
    assert meta["source"] == "boston-seaport.osm.pbf" and len(meta["source_sha256"]) == 64
    assert (
        meta["preset"] == "pmapnet" and "tertiary_link" in meta["categories"] and "living_street" in meta["categories"]
    )
    assert meta["margin_m"] == 250 and meta["tool"].startswith("sdprior ") and meta["created"]


def test_clipped_to_extent_plus_margin():
    sdmap = extract("boston-seaport", margin_m=0)
    assert sdmap.metadata["margin_m"] == 0 and sdmap.clip_bounds == (0, 0, 2979.5, 2118.1)
    xmin, ymin, xmax, ymax = sdmap.bounds
    city = get_city("boston-seaport")
    assert xmin >= -1e-6 and ymin >= -1e-6 and xmax <= city.extent[0] + 1e-6 and ymax <= city.extent[1] + 1e-6


def test_clipping_cuts_geometry_at_the_box(tmp_path):
    cities = tmp_path / "c.toml"
    cities.write_text('[[city]]\nname = "seaport-core"\norigin = [42.3468, -71.0440]\nextent = [600, 400]\n')
    gdf = extract("seaport-core", cities_file=cities, osm=BOSTON_PBF, margin_m=0).gdf
    assert 0 < len(gdf) < 372
    xmin, ymin, xmax, ymax = gdf.total_bounds
    assert xmin == pytest.approx(0, abs=1e-6) or xmin > 0
    assert ymin >= -1e-6 and xmax <= 600 + 1e-6 and ymax <= 400 + 1e-6
    assert gdf["length_m"].sum() < 34470


def test_presets_and_adjustments():
    roads = extract("boston-seaport", preset="osm-roads")
    assert {"motorway", "motorway_link", "busway", "pedestrian"} <= set(roads.column("highway"))
    assert set(roads.column("category")) == {"road", "link", "special"}
    no_link = extract("boston-seaport", exclude=["link"])
    assert len(no_link) == 372 - 7
    plus = extract("boston-seaport", include=["motorway"])
    assert len(plus) == 372 + 13


def test_area_and_underground_ways_are_dropped(tmp_path):
    osm = tmp_path / "t.osm"
    nodes = "".join(f'<node id="{i}" version="1" lat="42.34{i}" lon="-71.04{i}"/>' for i in range(1, 9))
    ways = (
        '<way id="10" version="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="primary"/></way>'
        '<way id="11" version="1"><nd ref="2"/><nd ref="3"/><tag k="highway" v="primary"/><tag k="tunnel" v="yes"/></way>'
        '<way id="12" version="1"><nd ref="3"/><nd ref="4"/><tag k="highway" v="primary"/><tag k="layer" v="-1"/></way>'
        '<way id="13" version="1"><nd ref="4"/><nd ref="5"/><nd ref="6"/><nd ref="4"/><tag k="highway" v="pedestrian"/><tag k="area" v="yes"/></way>'
        '<way id="14" version="1"><nd ref="6"/><nd ref="7"/><tag k="highway" v="residential"/><tag k="tunnel" v="building_passage"/>'
        '<tag k="lanes" v="2"/><tag k="name" v="Passage"/></way>'
    )
    osm.write_text(f'<?xml version="1.0"?><osm version="0.6" generator="test">{nodes}{ways}</osm>')
    sdmap = extract("boston-seaport", osm=osm, preset="osm-roads")
    assert list(sdmap.column("osm_id")) == [10]
    meta = sdmap.metadata
    assert meta["dropped"]["underground"] == 3 and meta["dropped"]["area"] == 1
    kept = extract("boston-seaport", osm=osm, keep_tunnels=True, preset="osm-roads").gdf
    assert sorted(kept["osm_id"]) == [10, 11, 12, 14]
    assert kept.set_index("osm_id").loc[14, "lanes"] == 2


def test_compressed_xml_input(tmp_path):
    import bz2
    import gzip

    import pyproj

    xml = (
        b'<?xml version="1.0"?><osm version="0.6"><node id="1" version="1" lat="42.345" lon="-71.045"/>'
        b'<node id="2" version="1" lat="42.346" lon="-71.046"/><way id="5" version="1"><nd ref="1"/><nd ref="2"/>'
        b'<tag k="highway" v="tertiary"/></way></osm>'
    )
    for suffix, data in ((".osm.gz", gzip.compress(xml)), (".osm.bz2", bz2.compress(xml))):
        path = tmp_path / f"x{suffix}"
        path.write_bytes(data)
        gdf = extract("boston-seaport", osm=path).gdf
        geodesic = pyproj.Geod(ellps="WGS84").inv(-71.045, 42.345, -71.046, 42.346)[2]
        assert list(gdf["osm_id"]) == [5] and gdf["length_m"].iloc[0] == pytest.approx(geodesic, abs=0.01)


def test_frame_option_changes_coordinates(boston_sdmap):
    sdmap = extract("boston-seaport", frame="devkit-spherical")
    a = shapely.get_coordinates(sdmap.geometry)
    b = shapely.get_coordinates(boston_sdmap.geometry)
    shift = np.abs(a - b).max()
    assert 0.1 < shift < 10
    assert sdmap.metadata["frame"] == "devkit-spherical"


def test_default_output_goes_to_the_data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path))  # its own: the session's stays default-only
    default = default_store_path("boston-seaport")
    written = extract_store("boston-seaport")
    assert written.path == default and default.is_file() and written.sha256 == load_sdmap(default).sha256
    other = extract_store("boston-seaport", include_service=True)
    assert other.path != default and other.path.parent == default.parent
    assert other.path.name.startswith("boston-seaport-") and len(load_sdmap(other.path)) == 766
    assert data_dir_stores("boston") == (default, [other.path])
    assert describe_options(other.metadata, "boston-seaport") == "--include-service"
    # the default selection, however spelled, is the default store
    assert extract_store("boston-seaport", include=["residential"], preset="pmapnet").path == default
    assert sorted(p.name for p in default.parent.iterdir()) == sorted([default.name, other.path.name])


def test_describe_options_names_the_flags_of_non_default_extractions():
    meta = extract("boston-seaport", preset="osm-roads", exclude=["special"], include=["service"], margin_m=0).metadata
    assert (
        describe_options(meta, "boston-seaport")
        == "--preset osm-roads --include service --exclude "
        + ",".join(sorted(h for h, c in CATEGORY_OF.items() if c == "special"))
        + " --margin 0"
    )
    assert describe_options({"frame": "devkit-spherical", "keep_tunnels": True}, "boston") == (
        "--frame devkit-spherical --keep-tunnels"
    )
    assert describe_options({}, None) == "default options"


def test_a_source_outside_the_city_is_an_error_naming_its_box_and_distance(tmp_path):
    """No misplaced store: the Boston extract is 714 km from Pittsburgh, 15 142 km from Singapore."""
    with pytest.raises(InputFileError) as info:
        extract("PIT", osm=BOSTON_PBF)
    message = one_line_message(info)
    assert message.startswith("boston-seaport.osm.pbf does not cover PIT: its 372 ways lie in lat 42.3372..42.3567")
    assert "lon -71.0574..-71.0249, 714 km from the area within 50 km of PIT's origin" in message
    with pytest.raises(InputFileError, match="15142 km from singapore-onenorth's extent [+] 250 m margin"):
        extract_store("singapore-onenorth", osm=BOSTON_PBF, out=tmp_path / "s.parquet")
    assert list(tmp_path.iterdir()) == []


def test_coverage_is_the_extent_plus_margin_or_the_radius_around_the_origin(tmp_path):
    """A city box just beside the data fails; grown by the margin to touch it, it clips what it reaches."""
    city = get_city("boston-seaport")
    # a user city whose extent ends 1 km south of Boston's origin (the data starts ~100 m north of it)
    lat = city.origin_lat - math.degrees(2000.0 / 6371000.0)
    cities = tmp_path / "c.toml"
    cities.write_text(
        f'[[city]]\nname = "south"\norigin = [{lat}, {city.origin_lon}]\nextent = [3000, 1000]\n'
        f'[[city]]\nname = "far-south"\norigin = [{lat - 0.47}, {city.origin_lon}]\n'
        f'[[city]]\nname = "near-south"\norigin = [{lat - 0.40}, {city.origin_lon}]\n'
    )
    with pytest.raises(InputFileError, match=r"does not cover south: .*, 1\.[01] km from south's extent [+] 0 m"):
        extract("south", osm=BOSTON_PBF, cities_file=cities, margin_m=0)
    assert 0 < len(extract("south", osm=BOSTON_PBF, cities_file=cities, margin_m=1100)) < 372  # partly: clipped
    # no extent: data within COVERAGE_RADIUS_M (50 km) of the origin, about 0.45 degrees of latitude
    assert COVERAGE_RADIUS_M == 50_000
    with pytest.raises(InputFileError, match="far-south has no known extent"):
        extract("far-south", osm=BOSTON_PBF, cities_file=cities)
    assert len(extract("near-south", osm=BOSTON_PBF, cities_file=cities)) == 372  # not clipped


def test_default_store_builds_boston_on_first_use():
    default = default_store_path("boston-seaport")
    default.unlink(missing_ok=True)
    assert default_store("boston") == default and len(load_sdmap(default)) == 372
    mtime = default.stat().st_mtime_ns
    assert default_store("boston-seaport") == default and default.stat().st_mtime_ns == mtime  # reused
    with pytest.raises(InputFileError, match="no SD-map store for 'singapore-onenorth'"):
        default_store("singapore-onenorth")


def test_bad_margin_names_the_parameter():
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="margin_m must be a non-negative number"):
            extract("boston-seaport", margin_m=bad)


def test_load_sdmap_lines(boston_sdmap):
    assert len(boston_sdmap.lines) >= 372
    assert all(line.shape[1] == 2 and len(line) >= 2 for line in boston_sdmap.lines)
    assert len(boston_sdmap.line_category) == len(boston_sdmap.lines)


def test_embedded_data_is_found():
    assert embedded_osm_path("boston-seaport").is_file()
    assert embedded_osm_path("singapore-onenorth") is None


def test_a_source_around_the_city_with_no_way_inside_it(tmp_path):
    """Its box overlaps the city's, so it passes the coverage test; the clip then leaves nothing."""
    osm = tmp_path / "two.osm"
    nodes = [(1, 42.30, -71.10), (2, 42.301, -71.101), (3, 42.40, -71.00), (4, 42.401, -71.001)]
    osm.write_text(
        '<?xml version="1.0"?><osm version="0.6">'
        + "".join(f'<node id="{i}" version="1" lat="{lat}" lon="{lon}"/>' for i, lat, lon in nodes)
        + '<way id="5" version="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="primary"/></way>'
        '<way id="6" version="1"><nd ref="3"/><nd ref="4"/><tag k="highway" v="primary"/></way></osm>'
    )
    cities = tmp_path / "c.toml"
    cities.write_text('[[city]]\nname = "middle"\norigin = [42.35, -71.05]\nextent = [1000, 1000]\n')
    with pytest.raises(EmptyResultError, match="two.osm: none of its 2 selected ways lies inside middle"):
        extract("middle", osm=osm, cities_file=cities)


def test_big_layer_values_and_the_reason_when_nothing_is_left(tmp_path):
    osm = tmp_path / "t.osm"
    osm.write_text(
        '<?xml version="1.0"?><osm version="0.6"><node id="1" version="1" lat="42.345" lon="-71.045"/>'
        '<node id="2" version="1" lat="42.346" lon="-71.046"/><node id="3" version="1" lat="42.347" lon="-71.047"/>'
        '<way id="5" version="1"><nd ref="1"/><nd ref="2"/><tag k="highway" v="primary"/><tag k="layer" v="500"/></way>'
        '<way id="6" version="1"><nd ref="2"/><nd ref="3"/><tag k="highway" v="primary"/><tag k="tunnel" v="yes"/></way>'
        "</osm>"
    )
    assert list(extract("boston-seaport", osm=osm).column("layer")) == [500]
    only_tunnel = tmp_path / "u.osm"
    only_tunnel.write_text(osm.read_text().replace('<tag k="layer" v="500"/>', '<tag k="layer" v="-2"/>'))
    with pytest.raises(EmptyResultError, match="dropped: .*2 underground"):
        extract("boston-seaport", osm=only_tunnel)


def test_console_script_end_to_end(tmp_path):
    """The `sdprior` command in its own process: where it wrote and how to use it, then `info`."""
    exe = [sys.executable, "-m", "cli.sdprior"]
    env = {**os.environ, "SDPRIOR_DATA_DIR": str(tmp_path / "data")}
    store = tmp_path / "b.parquet"
    ok = subprocess.run(
        exe + ["extract", "--city", "boston", "--out", str(store)], capture_output=True, text=True, cwd=REPO, env=env
    )
    assert ok.returncode == 0 and ok.stderr == "", ok.stderr
    assert ok.stdout.splitlines() == [
        f"boston-seaport: 372 ways, 34.47 km (pmapnet; frame topocentric) from boston-seaport.osm.pbf -> {store}",
        f"use it with --sdmap {store} (--city boston-seaport uses the default-options store in "
        f"{tmp_path / 'data' / 'sdmaps'}, built from the embedded data on first use)",
    ]
    info = subprocess.run(exe + ["info", str(store), "--json"], capture_output=True, text=True, cwd=REPO)
    summary = json.loads(info.stdout)
    assert info.returncode == 0 and summary["ways"] == 372 and summary["km"] == pytest.approx(34.471, abs=5e-4)
    text = subprocess.run(exe + ["info", str(store)], capture_output=True, text=True, cwd=REPO)
    assert text.returncode == 0 and text.stdout.startswith(f"{store}: 372 ways, 34.47 km\n")
    assert "    secondary         182" in text.stdout and "  extracted with default options\n" in text.stdout


def test_extract_says_which_flag_finds_the_store(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path / "data"))
    stores = tmp_path / "data" / "sdmaps"
    pit = ["extract", "--city", "PIT", "--osm", AV2_SD / "PIT.geojson"]
    status, out, err = run_cli(capsys, *pit, "--include-service")
    (service,) = stores.iterdir()
    assert status == 0 and err == "" and out.splitlines()[1] == f"use it with --city PIT (or --sdmap {service})"
    status, out, _ = run_cli(capsys, *pit, "--margin", "10")
    (margin,) = set(stores.iterdir()) - {service}
    assert out.splitlines()[1] == (
        f"use it with --sdmap {margin} (--city PIT refuses to choose: there are several stores of PIT in {stores} "
        "and no default-options one)"
    )
    status, out, _ = run_cli(capsys, *pit)
    assert out.splitlines()[1] == f"use it with --city PIT (or --sdmap {stores / 'PIT.parquet'})"
    status, out, _ = run_cli(capsys, *pit, "--keep-tunnels", "--out", tmp_path / "t.parquet")
    assert (
        out.splitlines()[1]
        == f"use it with --sdmap {tmp_path / 't.parquet'} (--city PIT uses {stores / 'PIT.parquet'})"
    )
    status, out, err = run_cli(capsys, "info", margin)
    assert status == 0 and "  extracted with --margin 10\n" in out
    status, out, err = run_cli(
        capsys, "rasterize", "--city", "PIT", "--pose", "1470,211.5,19.2", "--out", tmp_path / "r.npy"
    )
    listed = ", ".join(
        f"{p.name} ({'--margin 10' if p == margin else '--include-service'})" for p in sorted([margin, service])
    )
    assert status == 0 and err == (
        f"sdprior: warning: city PIT: using its default-options store {stores / 'PIT.parquet'}; the same directory "
        f"also has 2 stores of PIT extracted with other options ({listed}): pass --sdmap STORE to use one of them\n"
    )


def test_osm_content_is_recognised_whatever_the_name(tmp_path):
    """sniff_osm_content: PBF by its OSMHeader block, XML by its <osm> root (also gzip/bzip2-compressed);
    vector files, other text and unreadable files are not OSM."""
    import bz2
    import gzip

    xml = b'\xef\xbb\xbf<?xml version="1.0"?>\n<!-- c -->\n<osm version="0.6"><node id="1" lat="1" lon="2"/></osm>'
    files = {
        "a.shp": BOSTON_PBF.read_bytes(),
        "b.geojson": xml,
        "c.gpkg": gzip.compress(xml),
        "d.parquet": bz2.compress(xml),
        "e.json": b'{"type": "FeatureCollection", "features": []}',
        "f.xml": b'<?xml version="1.0"?><osmChange version="0.6"/>',
        "g.gz": gzip.compress(b"x,y\n1,2\n"),
        "h.shp": b"",
        "i.shp": b"\x00\x00\x00\x0d" + b"\x00" * 20,
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    found = {name: sniff_osm_content(tmp_path / name) for name in files}
    assert found == {
        "a.shp": "pbf",
        "b.geojson": "xml",
        "c.gpkg": "gz",
        "d.parquet": "bz2",
        "e.json": None,
        "f.xml": None,
        "g.gz": None,
        "h.shp": None,
        "i.shp": None,
    }
    assert sniff_osm_content(BOSTON_SHP) is None and sniff_osm_content(AV2_SD / "PIT.geojson") is None
    assert sniff_osm_content(tmp_path / "missing.shp") is None and sniff_osm_content(tmp_path) is None


def test_an_osm_file_under_a_vector_name_is_refused_before_reading(tmp_path):
    (tmp_path / "boston.osm.shp").write_bytes(BOSTON_PBF.read_bytes())
    with pytest.raises(
        InputFileError, match=r"^boston.osm.shp: this is an OSM PBF file .*rename it to boston.osm.pbf "
    ) as info:
        extract("boston-seaport", osm=tmp_path / "boston.osm.shp")
    one_line_message(info)
    assert len(extract("boston-seaport", osm=BOSTON_SHP)) == 372  # a real shapefile still reads
