"""City registry and map frames: lookups, user cities, frame definitions, round trips."""

from __future__ import annotations

import json

import numpy as np
import pyproj
import pytest
from conftest import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.cities import BUILTIN_CITIES, get_city, load_registry, read_cities_file
from sdprior.errors import CityError, FrameError
from sdprior.settings import COVERAGE_RADIUS_M

WGS84_A = 6378137.0
WGS84_F = 1 / 298.257223563


def enu_reference(lat, lon, lat0, lon0):
    """East/north of points on the WGS84 ellipsoid in the tangent plane at (lat0, lon0), via ECEF."""
    e2 = WGS84_F * (2 - WGS84_F)

    def ecef(la, lo):
        la, lo = np.radians(la), np.radians(lo)
        n = WGS84_A / np.sqrt(1 - e2 * np.sin(la) ** 2)
        return np.stack([n * np.cos(la) * np.cos(lo), n * np.cos(la) * np.sin(lo), n * (1 - e2) * np.sin(la)])

    d = ecef(np.asarray(lat), np.asarray(lon)) - ecef(lat0, lon0)[:, None]
    la0, lo0 = np.radians(lat0), np.radians(lon0)
    east = -np.sin(lo0) * d[0] + np.cos(lo0) * d[1]
    north = -np.sin(la0) * np.cos(lo0) * d[0] - np.sin(la0) * np.sin(lo0) * d[1] + np.cos(la0) * d[2]
    return east, north


def test_builtin_cities_present():
    names = {c.name for c in BUILTIN_CITIES}
    assert {"boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown"} <= names
    assert {"ATX", "DTW", "MIA", "PAO", "PIT", "WDC"} <= names


@pytest.mark.parametrize(
    "alias,name", [("PIT", "PIT"), ("pittsburgh", "PIT"), ("pit", "PIT"), ("Boston", "boston-seaport")]
)
def test_aliases(alias, name):
    assert get_city(alias).name == name


def test_unknown_city_suggests_close_names():
    with pytest.raises(CityError, match="boston-seaport"):
        get_city("boston-seeport")


def test_topocentric_frame_is_enu_of_the_origin():
    city = get_city("boston-seaport")
    rng = np.random.default_rng(0)
    lat = city.origin_lat + rng.uniform(-0.01, 0.04, 500)
    lon = city.origin_lon + rng.uniform(-0.01, 0.05, 500)
    x, y = city.to_city(lon, lat)
    east, north = enu_reference(lat, lon, city.origin_lat, city.origin_lon)
    assert np.abs(x - east).max() < 1e-6 and np.abs(y - north).max() < 1e-6


def test_devkit_spherical_frame_matches_the_bearing_distance_formula():
    city = get_city("boston-seaport")
    x = np.array([0.0, 100.0, 2979.5, 1500.0])
    y = np.array([0.0, 2000.0, 2118.1, -300.0])
    lon, lat = city.to_wgs84(x, y, "devkit-spherical")
    r = 6378137.0
    bearing, dist = np.arctan2(x, y), np.hypot(x, y)
    la1, lo1 = np.radians(city.origin_lat), np.radians(city.origin_lon)
    la2 = np.arcsin(np.sin(la1) * np.cos(dist / r) + np.cos(la1) * np.sin(dist / r) * np.cos(bearing))
    lo2 = lo1 + np.arctan2(
        np.sin(bearing) * np.sin(dist / r) * np.cos(la1), np.cos(dist / r) - np.sin(la1) * np.sin(la2)
    )
    assert np.allclose(lat, np.degrees(la2), atol=1e-10) and np.allclose(lon, np.degrees(lo2), atol=1e-10)


def test_mercator_scaled_frame_is_web_mercator_times_cos_lat():
    city = get_city("boston-seaport")
    lon, lat = np.array([-71.03, -71.05]), np.array([42.35, 42.34])
    x, y = city.to_city(lon, lat, "mercator-scaled")
    to3857 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True)
    mx, my = to3857.transform(lon, lat)
    ox, oy = to3857.transform(city.origin_lon, city.origin_lat)
    k = np.cos(np.radians(city.origin_lat))
    assert np.allclose(x, (mx - ox) * k, atol=1e-6) and np.allclose(y, (my - oy) * k, atol=1e-6)


def test_frames_differ_by_metres_over_the_map():
    city = get_city("boston-seaport")
    lon, lat = city.to_wgs84(2979.5, 2118.1)
    xs = [city.to_city(lon, lat, f)[0] for f in city.frames]
    assert 0.5 < max(xs) - min(xs) < 20


def test_av2_frame_is_utm_minus_origin():
    city = get_city("PIT")
    utm = pyproj.Proj(proj="utm", zone=17, ellps="WGS84", datum="WGS84", units="m")
    lon, lat = np.array([-80.0, -79.99]), np.array([40.44, 40.45])
    e, n = utm(lon, lat)
    e0, n0 = utm(city.origin_lon, city.origin_lat)
    x, y = city.to_city(lon, lat)
    assert np.allclose(x, e - e0, atol=1e-6) and np.allclose(y, n - n0, atol=1e-6)
    assert city.extent is None and city.bounds(250) is None


def test_frame_not_available_for_city():
    with pytest.raises(FrameError):
        get_city("PIT").crs("topocentric")


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from([c.name for c in BUILTIN_CITIES]),
    x=st.floats(-5000, 5000),
    y=st.floats(-5000, 5000),
    frame_index=st.integers(0, 2),
)
def test_city_wgs84_round_trip_below_a_millimetre(name, x, y, frame_index):
    city = get_city(name)
    frame = city.frames[frame_index % len(city.frames)]
    lon, lat = city.to_wgs84(x, y, frame)
    x2, y2 = city.to_city(lon, lat, frame)
    assert abs(float(x2) - x) < 1e-3 and abs(float(y2) - y) < 1e-3


def test_crs_is_usable_by_gis_tools():
    crs = get_city("boston-seaport").crs()
    assert crs.is_projected and crs.axis_info[0].unit_name == "metre"
    assert "Orthographic" in crs.to_wkt()


def test_user_cities_from_toml_and_json(tmp_path):
    toml = tmp_path / "cities.toml"
    toml.write_text(
        '[[city]]\nname = "zurich-oerlikon"\naliases = ["ZRH"]\norigin = [47.4106, 8.5446]\nextent = [2000, 1500]\n'
        '[[city]]\nname = "utm-town"\norigin = [40.0, -80.0]\nframe = "utm-offset"\nutm_zone = 17\n'
    )
    registry = load_registry(toml)
    zurich = registry.get("zrh")
    assert zurich.dataset == "custom" and zurich.extent == (2000.0, 1500.0)
    x, y = zurich.to_city(8.5446, 47.4106)
    assert abs(x) < 1e-6 and abs(y) < 1e-6
    x, y = registry.get("utm-town").to_city(-80.0, 40.0)
    assert abs(x) < 1e-6 and abs(y) < 1e-6
    js = tmp_path / "cities.json"
    js.write_text(json.dumps({"cities": [{"name": "a-town", "origin": [10, 20]}]}))
    assert read_cities_file(js)[0].name == "a-town"


@pytest.mark.parametrize(
    "body,message",
    [
        ("[[city]]\norigin = [1, 2]\n", "'name'"),
        ('[[city]]\nname = "x"\norigin = [95, 2]\n', "out of range"),
        ('[[city]]\nname = "x"\norigin = [1]\n', "'origin'"),
        ('[[city]]\nname = "x"\norigin = [1, 2]\nextent = [-5, 3]\n', "'extent'"),
        ('[[city]]\nname = "x"\norigin = [1, 2]\nframe = "lambert"\n', "unknown frame"),
        ('[[city]]\nname = "x"\norigin = [1, 2]\nframe = "utm-offset"\n', "utm_zone"),
        ('[[city]]\nname = "x"\norigin = [1, 2]\ncolour = "red"\n', "unknown field"),
        ('[[city]]\nname = "PIT"\norigin = [1, 2]\n', "already used"),
        ('[[city]\nname = "x"', "not valid TOML"),
    ],
)
def test_invalid_user_cities(tmp_path, body, message):
    path = tmp_path / "c.toml"
    path.write_text(body)
    with pytest.raises(CityError, match=message):
        load_registry(path)


def test_out_of_range_coordinates():
    with pytest.raises(FrameError, match="out of range"):
        get_city("boston-seaport").to_city(200.0, 42.0)


def test_coverage_box_is_the_extent_plus_margin_or_the_radius():
    assert get_city("boston").coverage_bounds(250) == (-250, -250, 2979.5 + 250, 2118.1 + 250)
    assert get_city("PIT").coverage_bounds(250) == (
        -COVERAGE_RADIUS_M,
        -COVERAGE_RADIUS_M,
        COVERAGE_RADIUS_M,
        COVERAGE_RADIUS_M,
    )


def test_cities_command(capsys, tmp_path):
    status, out, _ = run_cli(capsys, "cities", "--json")
    cities = {c["name"]: c for c in json.loads(out)}
    assert status == 0 and set(cities) >= {"boston-seaport", "PIT"}
    assert cities["PIT"]["default_frame"] == "utm-offset" and cities["PIT"]["utm_zone"] == 17
    status, out, _ = run_cli(capsys, "cities")
    assert status == 0 and out.splitlines()[0].startswith("name") and "boston-seaport" in out
    assert "unknown (no clip)" in out.splitlines()[-1]  # the AV2 cities have no extent


def test_to_dict_describes_the_city():
    d = get_city("PIT").to_dict()
    assert d["name"] == "PIT" and d["dataset"] == "av2" and d["extent"] is None and d["utm_zone"] == 17
    assert d["aliases"] == ["pit", "pittsburgh"] and d["frames"] == ["utm-offset"] and "+proj=tmerc" in d["crs"]
    assert json.loads(json.dumps(d)) == d
    boston = get_city("boston").to_dict()
    assert boston["origin"] == [42.336849169438615, -71.05785369873047] and boston["extent"] == [2979.5, 2118.1]


def test_importing_the_data_modules_loads_no_heavy_dependency():
    """numpy and shapely only: pyproj, pyarrow, geopandas... come with the first call that needs them."""
    import subprocess
    import sys

    from conftest import REPO

    code = (
        "import sys; import sdprior.cities, sdprior.frames, sdprior.store, sdprior.atomicio, sdprior.osm, "
        "sdprior.poses; heavy = ('geopandas', 'pandas', 'osmium', 'pyproj', 'pyarrow', 'ijson', 'tqdm', 'cv2', "
        "'torch'); print([m for m in heavy if m in sys.modules])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr
