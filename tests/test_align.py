"""SD↔HD alignment: transforms, robust ICP, the road-centre estimate, reports, corrected stores, PNGs."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import shapely
from conftest import ALIGN_REPORT_KEYS, AV2_LOG, AV2_SD, BOSTON_MAP, assert_no_leftovers
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.align import (
    ICPResult,
    Similarity2D,
    align,
    fit_icp,
    fit_similarity,
    render_alignment_png,
    write_aligned_store,
)
from sdprior.align.geometry import carriageway_lanes, line_index, road_centre_lines
from sdprior.align.stats import HISTOGRAM_EDGES_M, distance_stats, grid_stats, histogram
from sdprior.errors import ConfigError, EmptyResultError
from sdprior.hdmap import HDMap, load_hdmap
from sdprior.store import SDMap, load_sdmap


@pytest.fixture(scope="module")
def av2_hd() -> HDMap:
    return load_hdmap(AV2_LOG)


@pytest.fixture(scope="module")
def pit_sdmap(tmp_path_factory) -> SDMap:
    from sdprior.osm.extract import extract_store

    out = tmp_path_factory.mktemp("pit") / "PIT.parquet"
    extract_store(city="PIT", osm=AV2_SD / "PIT.geojson", out=out)
    return load_sdmap(out)


def _truth(kind: str, pivot) -> Similarity2D:
    return {
        "translation": Similarity2D(0.9, -0.6, 0.0, 1.0, pivot),
        "rigid": Similarity2D(0.7, -0.5, 0.25, 1.0, pivot),
        "similarity": Similarity2D(0.6, 0.4, -0.2, 1.003, pivot),
    }[kind]


transforms = st.builds(
    Similarity2D,
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-180, 180),
    st.floats(0.5, 2.0),
    st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
)
point_sets = st.integers(0, 2**31).map(lambda seed: np.random.default_rng(seed).uniform(-500, 500, size=(30, 2)))


@settings(max_examples=50, deadline=None)
@given(t=transforms, pts=point_sets, pivot=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)))
def test_transform_inverse_pivot_and_matrix(t, pts, pivot):
    moved = t.apply(pts)
    assert np.allclose(t.inverse().apply(moved), pts, atol=1e-6)
    assert np.allclose(t.with_pivot(pivot).apply(pts), moved, atol=1e-6)
    homog = np.column_stack([pts, np.ones(len(pts))]) @ t.matrix.T
    assert np.allclose(homog[:, :2], moved, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(t=transforms, pts=point_sets, kind=st.sampled_from(["translation", "rigid", "similarity"]))
def test_closed_form_fit_is_exact(t, pts, kind):
    truth = {
        "translation": Similarity2D(t.tx, t.ty, 0.0, 1.0, t.pivot),
        "rigid": Similarity2D(t.tx, t.ty, t.rotation_deg, 1.0, t.pivot),
        "similarity": t,
    }[kind]
    got = fit_similarity(pts, truth.apply(pts), kind, pivot=t.pivot)
    assert np.allclose(got.apply(pts), truth.apply(pts), atol=1e-6)
    assert got.scale > 0


def test_fit_never_reflects():
    pts = np.random.default_rng(0).normal(size=(50, 2))
    mirrored = pts * np.array([-1.0, 1.0])
    got = fit_similarity(pts, mirrored, "rigid")
    assert np.linalg.det(got.linear) > 0
    with pytest.raises(ConfigError, match="kind: unknown fit 'affine'"):
        fit_similarity(pts, pts, "affine")


def test_transform_to_dict_matches_the_matrix():
    t = Similarity2D(1.5, -2.0, 30.0, 1.1, (100.0, 50.0))
    data = t.to_dict()
    assert set(data) == {"tx_m", "ty_m", "rotation_deg", "scale", "pivot", "matrix"}
    assert np.allclose(data["matrix"], t.matrix) and data["pivot"] == [100.0, 50.0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.tx = 0.0  # type: ignore[misc]


@pytest.mark.parametrize("kind", ["translation", "rigid", "similarity"])
def test_recovers_a_known_transform(av2_hd, kind):
    lanes = carriageway_lanes(av2_hd)
    pivot = tuple(np.concatenate(lanes).mean(axis=0))
    truth = _truth(kind, pivot)
    sdmap = SDMap.from_lines([truth.apply(line) for line in lanes], city="PIT")
    report = align(sdmap, av2_hd, fit=kind)
    got = report.transform.with_pivot(pivot)
    want = truth.inverse()
    assert abs(got.tx - want.tx) < 0.01 and abs(got.ty - want.ty) < 0.01
    assert abs(got.rotation_deg - want.rotation_deg) < 0.01
    assert abs(got.scale - want.scale) < 1e-4
    assert report.icp["converged"]
    assert report.stats["before"]["lanes"]["median_m"] > 0.3
    assert report.stats["after"]["lanes"]["median_m"] < 0.01


def test_trimmed_fit_ignores_outliers(av2_hd):
    lanes = carriageway_lanes(av2_hd)
    pivot = tuple(np.concatenate(lanes).mean(axis=0))
    truth = _truth("rigid", pivot)
    rng = np.random.default_rng(0)
    outliers = []  # 60 stray 15 m segments 3-7 m off the lanes: about 20 % of the SD length
    for _ in range(60):
        line = lanes[rng.integers(len(lanes))]
        start = line[rng.integers(len(line) - 1)]
        d = rng.normal(size=2)
        start = start + d / np.linalg.norm(d) * rng.uniform(3, 7)
        angle = rng.uniform(0, np.pi)
        outliers.append(np.array([start, start + 15 * np.array([math.cos(angle), math.sin(angle)])]))
    sdmap = SDMap.from_lines([truth.apply(line) for line in lanes] + outliers)
    want = truth.inverse()

    def error(report):
        got = report.transform.with_pivot(pivot)
        return math.hypot(got.tx - want.tx, got.ty - want.ty), abs(got.rotation_deg - want.rotation_deg)

    shift, turn = error(align(sdmap, av2_hd, fit="rigid", robust="trimmed", trim=0.8))
    assert shift < 0.01 and turn < 0.01
    plain_shift, _ = error(align(sdmap, av2_hd, fit="rigid", robust="trimmed", trim=1.0))
    assert plain_shift > 10 * max(shift, 1e-3)  # without trimming the outliers pull the fit away


def test_road_centres_follow_the_osm_ways_of_the_synthetic_map(boston_sdmap):
    # the synthetic nuScenes map puts lanes either side of the OSM ways: its road centres are the ways
    hd = load_hdmap(BOSTON_MAP)
    report = align(boston_sdmap, hd)
    before = report.stats["before"]
    assert before["road_centre"]["median_m"] < 0.1
    half_lane = 3.5 / 2
    assert abs(before["lanes"]["median_m"] - half_lane) < 0.1


def test_road_centre_of_a_two_lane_road():
    # lanes at y = -1.75 (eastbound) and +1.75 (westbound); a one-way road of two lanes at y = 50 / 53.5
    lanes = [
        np.array([[0.0, -1.75], [100.0, -1.75]]),
        np.array([[100.0, 1.75], [0.0, 1.75]]),
        np.array([[0.0, 50.0], [100.0, 50.0]]),
        np.array([[0.0, 53.5], [100.0, 53.5]]),
    ]
    hd = HDMap({}, lanes, (0.0, -5.0, 100.0, 60.0))
    centres = road_centre_lines(hd)
    pts = np.concatenate(centres)
    on_two_way = pts[pts[:, 1] < 20]
    on_one_way = pts[pts[:, 1] > 20]
    assert np.allclose(on_two_way[:, 1], 0.0) and np.allclose(on_one_way[:, 1], 51.75)


def test_line_index_nearest():
    lines = [np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.0, 5.0], [0.0, 5.0], [0.0, 15.0]])]
    index = line_index(lines)
    assert len(index) == 2 and index.n_lines == 2  # the zero-length segment is dropped, nothing is cut
    foot, dist, piece = index.nearest(np.array([[3.0, 2.0], [-1.0, 9.0], [12.0, 0.0]]))
    assert np.allclose(foot, [[3.0, 0.0], [0.0, 9.0], [10.0, 0.0]]) and np.allclose(dist, [2.0, 1.0, 2.0])
    assert index.line[piece].tolist() == [0, 1, 0]
    # long segments stay whole: the feet lie on the very segments of the lines
    long = line_index([np.array([[0.0, 0.0], [1000.0, 0.0]])])
    assert len(long) == 1 and np.array_equal(long.ends, [[1000.0, 0.0]])


def test_icp_on_a_segment_index():
    square = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0], [0.0, 0.0]])
    index = line_index([square])
    along = np.linspace(5, 95, 30)
    pts = np.concatenate([np.column_stack([along, np.zeros(30)]), np.column_stack([np.zeros(30), along])])
    shifted = pts + [0.6, -0.4]
    result = fit_icp(shifted, index, "translation", pivot=(50.0, 50.0))
    assert isinstance(result, ICPResult) and result.converged and result.inliers >= 0.8 * len(pts) - 1
    assert np.allclose(result.transform.apply(shifted), pts, atol=1e-4)  # converged: steps below 1e-5 m
    with pytest.raises(EmptyResultError, match="fewer than 3 SD points"):
        fit_icp(shifted + 1000.0, index, "rigid")


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"kind": "affine"}, "fit"),
        ({"robust": "cauchy"}, "robust"),
        ({"trim": 0.0}, "trim"),
        ({"trim": 1.5}, "trim"),
        ({"huber_m": -1.0}, "huber_m"),
        ({"max_distance_m": float("nan")}, "max_distance_m"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"tol_m": 0.0}, "tol_m"),
    ],
)
def test_icp_bad_arguments_name_the_parameter(kwargs, name):
    index = line_index([np.array([[0.0, 0.0], [10.0, 0.0]])])
    with pytest.raises(ConfigError, match=rf"^{name}\b") as info:
        fit_icp(np.zeros((5, 2)), index, **kwargs)
    assert "\n" not in str(info.value)


def test_statistics_helpers():
    d = np.array([0.1, 0.4, 1.2, 2.6, 12.0, np.inf])
    st_ = distance_stats(d)
    assert st_["count"] == 5 and st_["median_m"] == 1.2 and st_["within_1m"] == 0.4
    counts = histogram(d)
    assert sum(counts) == 5 and len(counts) == len(HISTOGRAM_EDGES_M) - 1 and counts[-1] == 1
    xy = np.random.default_rng(1).uniform(0, 30, size=(200, 2))
    cells = grid_stats(xy, {"before": np.ones(200)}, (0.0, 0.0, 30.0, 30.0))
    assert sum(c["count"] for c in cells) == 200 and len(cells) == 9
    assert distance_stats(np.array([]))["median_m"] is None


def test_errors(av2_hd):
    far = SDMap.from_lines([np.array([[1e5, 1e5], [1e5 + 100, 1e5]])])
    with pytest.raises(EmptyResultError, match="no SD line lies on the HD map"):
        align(far, av2_hd)
    no_lanes = HDMap(av2_hd.class_lines, [], av2_hd.bounds)
    with pytest.raises(EmptyResultError, match="no lane centre lines"):
        align(far, no_lanes)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"fit": "affine"}, "fit"),
        ({"reference": "kerb"}, "reference"),
        ({"robust": "cauchy"}, "robust"),
        ({"trim": 0.0}, "trim"),
        ({"trim": 1.01}, "trim"),
        ({"huber_m": -0.5}, "huber_m"),
        ({"spacing_m": 0.0}, "spacing_m"),
        ({"spacing_m": float("inf")}, "spacing_m"),
        ({"margin_m": -1.0}, "margin_m"),
        ({"reach_m": -1.0}, "reach_m"),
        ({"max_distance_m": -8.0}, "max_distance_m"),
        ({"grid_cells": 0}, "grid_cells"),
    ],
)
def test_bad_arguments_name_the_parameter(av2_hd, kwargs, name):
    sdmap = SDMap.from_lines([np.array([[0.0, 0.0], [100.0, 0.0]])])
    with pytest.raises(ConfigError, match=rf"^{name}\b") as info:
        align(sdmap, av2_hd, **kwargs)
    assert "\n" not in str(info.value)


def test_maps_of_different_cities_are_refused(av2_hd):
    boston = SDMap.from_lines([np.array([[0.0, 0.0], [100.0, 0.0]])], city="boston")
    with pytest.raises(ConfigError, match="'boston-seaport' but the HD map is of 'PIT'"):
        align(boston, av2_hd)
    unknown = SDMap.from_lines(carriageway_lanes(av2_hd), city="not-a-registry-city")
    assert align(unknown, av2_hd).stats["before"]["lanes"]["median_m"] == 0.0  # unknown cities are not compared


def test_pit_report_and_corrected_store(av2_hd, pit_sdmap, tmp_path):
    report = align(pit_sdmap, av2_hd, fit="rigid", reference="road_centre")
    data = report.to_dict()
    assert set(data) == ALIGN_REPORT_KEYS
    assert data["transform"] == report.transform.to_dict()
    assert set(data["stats"]) == {"before", "after"}
    assert sum(data["histogram"]["before"]) == data["stats"]["before"]["road_centre"]["count"]
    text = report.format_text()
    before = data["stats"]["before"]["road_centre"]
    assert f"{before['median_m']:8.2f}{before['p90_m']:8.2f}" in text and "after rigid fit" in text
    with pytest.raises(dataclasses.FrozenInstanceError):
        report.fit = "none"  # type: ignore[misc]

    out = tmp_path / "PIT-aligned.parquet"
    write_aligned_store(pit_sdmap, report, out)
    moved = load_sdmap(out)
    meta = moved.metadata["alignment"]
    assert meta["fit"] == "rigid" and meta["residuals_after"] == report.stats["after"]
    assert meta["transform"] == report.transform.to_dict()
    assert moved.city == "PIT" and len(moved.gdf) == len(pit_sdmap.gdf)
    for a, b in zip(pit_sdmap.lines[:20], moved.lines[:20]):
        assert np.allclose(report.transform.apply(a), b)
    assert np.allclose(moved.gdf["length_m"], shapely.length(np.asarray(moved.gdf.geometry.values)))


def _near_colour(img: np.ndarray, bgr: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return (np.abs(img.astype(int) - np.array(bgr)) <= tol).all(axis=2)


def test_png(av2_hd, pit_sdmap, tmp_path):
    from sdprior.align.render import _SD_AFTER, _SD_BEFORE

    report = align(pit_sdmap, av2_hd, fit="translation")
    out = tmp_path / "align.png"
    render_alignment_png(report, av2_hd, out)
    img = cv2.imread(str(out))
    assert img is not None
    single = align(pit_sdmap, av2_hd)
    render_alignment_png(single, av2_hd, tmp_path / "one.png")
    one = cv2.imread(str(tmp_path / "one.png"))
    # two panels side by side: the before panel, then the after panel of the same width
    assert img.shape[0] == one.shape[0] and img.shape[1] == 2 * one.shape[1]
    left, right = img[:, : one.shape[1]], img[:, one.shape[1] :]
    assert np.array_equal(left, one)  # the before panel does not depend on the fit
    # the SD lines themselves are drawn (the legend's sample line alone is 25 x 2 pixels); the map area is
    # below the title bar (28 px) and above the legend and scale bar (white text, as light as the SD lines)
    left, right = left[28:-100], right[28:-100]
    assert _near_colour(left, _SD_BEFORE).sum() > 2000 and _near_colour(right, _SD_AFTER).sum() > 2000
    assert _near_colour(right, _SD_BEFORE).sum() < 100  # the after panel shows the moved lines only
    assert sorted(p.name for p in tmp_path.iterdir()) == ["align.png", "one.png"]
    assert_no_leftovers(tmp_path)


def test_sample_count_predicts_the_sampled_points(pit_sdmap):
    from sdprior.align.core import sample_count
    from sdprior.geometry import sample_polylines

    for spacing in (0.7, 5.0, 50.0):
        assert sample_count(pit_sdmap.lines, spacing) == len(sample_polylines(pit_sdmap.lines, spacing)[0])


def test_a_spacing_too_fine_for_the_memory_is_refused_unless_forced(pit_sdmap, av2_hd, monkeypatch):
    from sdprior.align.core import BYTES_PER_SD_POINT, sample_count

    points = sample_count(pit_sdmap.lines, 2.0)
    monkeypatch.setattr("sdprior.atomicio.available_memory_bytes", lambda: points * BYTES_PER_SD_POINT)
    align(pit_sdmap, av2_hd, spacing_m=4.0)
    with pytest.raises(ConfigError, match=r"spacing_m=2 m \([\d,]+ points\) needs about .* of memory .* force") as info:
        align(pit_sdmap, av2_hd, spacing_m=2.0)
    assert "\n" not in str(info.value)
    assert align(pit_sdmap, av2_hd, spacing_m=2.0, force=True).stats["before"]["lanes"]["count"] > 0


def test_progress_bar_of_the_steps(pit_sdmap, av2_hd, capsys):
    align(pit_sdmap, av2_hd, fit="translation", spacing_m=2.0)
    assert capsys.readouterr().err == ""  # progress=False by default
    align(pit_sdmap, av2_hd, fit="translation", spacing_m=2.0, progress=True)
    err = capsys.readouterr().err
    assert "align: measuring the fit" in err and "6/6" in err
