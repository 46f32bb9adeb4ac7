"""SD rasteriser on the real Boston Seaport store: lit roads, categories, agreement with P-MapNet's path."""

from __future__ import annotations

import importlib.util
import warnings

import numpy as np
import pytest
import shapely
from conftest import REPO

from sdprior.raster import rasterize
from sdprior.raster.poses import poses_along_lines


@pytest.fixture(scope="module")
def baseline():
    """The P-MapNet SD raster path re-implemented in benchmarks/pmapnet_baseline.py."""
    spec = importlib.util.spec_from_file_location("pmapnet_baseline", REPO / "benchmarks" / "pmapnet_baseline.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def centre_lit(raster: np.ndarray) -> bool:
    """Whether the pixels around the ego (rows 99/100, columns 199/200 of 120 x 60 m @0.3) are lit."""
    return bool(raster[..., 98:102, 198:202].any())


def test_poses_on_the_roads_light_the_ego_pixels(boston_sdmap):
    poses = poses_along_lines(boston_sdmap.lines, 20, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # on-road poses are inside the store's clip box: no warning
        rasters = rasterize(boston_sdmap, poses)
    assert rasters.shape == (20, 1, 200, 400)
    assert all(centre_lit(r) for r in rasters)
    # the pose follows the road's heading: the road goes on 6 m ahead and behind, near the centre rows
    # (except where a pose falls near a road's end or a sharp bend)
    along = [r[0, 90:110, 180].any() and r[0, 90:110, 220].any() for r in rasters]
    assert np.mean(along) >= 0.8


def test_named_road_along_its_heading(boston_sdmap):
    gdf = boston_sdmap.gdf
    summer = gdf[gdf["name"] == "Summer Street"].geometry
    longest = summer.iloc[int(np.argmax(summer.length.to_numpy()))]
    coords = shapely.get_coordinates(longest)
    k = len(coords) // 2
    (x0, y0), (x1, y1) = coords[k - 1], coords[k]
    pose = [(x0 + x1) / 2, (y0 + y1) / 2, np.degrees(np.arctan2(y1 - y0, x1 - x0))]
    plane = rasterize(boston_sdmap, pose)[0, 0]
    assert plane[97:103, 190:210].all()  # the road under the ego, along the centre rows
    facing_away = rasterize(boston_sdmap, [pose[0], pose[1], pose[2] + 90])[0, 0]
    assert facing_away[90:110, 197:203].any() and facing_away[:, 199].sum() > 0.5 * plane[:, 199].sum()


def test_link_roads_go_to_the_link_channel(boston_sdmap):
    links = [line for line, cat in zip(boston_sdmap.lines, boston_sdmap.line_category) if cat == "link"]
    assert links
    poses = poses_along_lines(links, 5, seed=2)
    rasters = rasterize(boston_sdmap, poses, channels="category")
    assert all(centre_lit(r[1]) for r in rasters)
    assert not rasters[:, 2:].any()  # the default preset keeps no special or service road here


def test_agreement_with_the_pmapnet_path(boston_sdmap, baseline):
    poses = poses_along_lines(boston_sdmap.lines, 6, seed=3)
    geoms = [shapely.linestrings(line) for line in boston_sdmap.lines]
    for range_m, resolution in (((120, 60), 0.3), ((60, 30), 0.15)):
        ours = rasterize(boston_sdmap, poses, range_m, resolution)
        theirs = baseline.pmapnet_rasterize(geoms, poses, range_m, resolution, resample="vectorised")
        assert ours.shape == theirs.shape and ours.sum() > 0
        ours_in_theirs, theirs_in_ours = baseline.agreement_within_1px(ours, theirs)
        assert ours_in_theirs >= 0.98 and theirs_in_ours >= 0.98


def test_a_store_path_is_read_like_its_map(boston_store, boston_sdmap):
    poses = poses_along_lines(boston_sdmap.lines, 4, seed=4)
    expected = rasterize(boston_sdmap, poses, channels="category")
    assert expected.any()
    for source in (boston_store, str(boston_store)):
        assert np.array_equal(rasterize(source, poses, channels="category"), expected)
