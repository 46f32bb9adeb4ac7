"""Raster pictures: written atomically, readable, oriented with left (+y) up and forward (+x) right."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import assert_no_leftovers

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError
from sdprior.grid import EgoGrid
from sdprior.raster import rasterize, save_raster_png
from sdprior.raster.colours import BACKGROUND_BGR, HD_CLASS_BGR, SD_CATEGORY_BGR
from sdprior.raster.png import render_sample
from sdprior.store import SDMap

# where the first sample's picture lies in a saved PNG: below the title strip (34 px), the sheet's gap
# (6 px) and the sample's label strip (24 px); 6 px from the left edge
FIRST_TILE_AT = (34 + 6 + 24, 6)


def left_road_map() -> SDMap:
    # a road 15 m to the left of an east-facing ego at the origin, and one ahead crossing the patch
    return SDMap.from_lines(
        [np.array([[-200.0, 15.0], [200.0, 15.0]]), np.array([[40.0, -100.0], [40.0, 100.0]])], ["road", "link"]
    )


def assert_shows_first_sample(
    image: np.ndarray, raster: np.ndarray, overlay: np.ndarray | None = None, overlay_names: list[str] | None = None
) -> None:
    """The saved picture holds the first sample's rendering (all but the decorations drawn over it)."""
    expected = render_sample(raster, overlay, scale=2, top_names=overlay_names)  # 400 x 200 px patches: scale 2
    row, col = FIRST_TILE_AT
    shown = image[row : row + expected.shape[0], col : col + expected.shape[1]]
    assert shown.shape == expected.shape
    assert np.all(shown == expected, axis=2).mean() > 0.95  # ego box, scale bar, axis glyph cover the rest
    assert (expected != (40, 40, 40)).any()  # and that rendering is not empty


def test_png_is_written_and_shows_left_up(tmp_path):
    poses = np.array([[0.0, 0.0, 0.0]])
    raster = rasterize(left_road_map(), poses, channels="category")
    out = save_raster_png(tmp_path / "preview.png", raster, poses, title="test")
    image = cv2.imread(str(out))
    assert out == tmp_path / "preview.png" and image is not None and image.ndim == 3 and image.shape[1] >= 400
    assert_no_leftovers(tmp_path)  # no temporary file left behind
    assert_shows_first_sample(image, raster[0])


def test_picture_orientation_left_up_forward_right():
    raster = rasterize(left_road_map(), [0.0, 0.0, 0.0], channels="category")[0]
    picture = render_sample(raster, scale=2)
    assert picture.shape == (400, 800, 3)
    road = np.all(picture == SD_CATEGORY_BGR["road"], axis=2)
    link = np.all(picture == SD_CATEGORY_BGR["link"], axis=2)
    assert np.flatnonzero(road.any(axis=1)).max() < 200  # the road 15 m to the left is in the upper half
    assert np.flatnonzero(link.any(axis=0)).min() > 400  # the road 40 m ahead is in the right half


def test_grid_overlay_and_other_modes(tmp_path):
    sdmap = left_road_map()
    poses = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 30.0], [0.0, 5.0, 90.0]])
    base = rasterize(sdmap, poses)
    overlay = rasterize(sdmap, poses, noise_xy_m=2.0, seed=1)
    one = cv2.imread(str(save_raster_png(tmp_path / "one.png", base[:1])))
    three = cv2.imread(
        str(save_raster_png(tmp_path / "grid.png", base, poses, overlay=overlay, overlay_names=["noisy"]))
    )
    assert three.shape[0] > one.shape[0]  # a grid of several samples
    assert_shows_first_sample(three, base[0], overlay[0], ["noisy"])
    for channels in ("distance", "direction"):
        rasters = rasterize(sdmap, poses, channels=channels)
        picture = cv2.imread(str(save_raster_png(tmp_path / f"{channels}.png", rasters, poses)))
        assert_shows_first_sample(picture, rasters[0])
        tile = render_sample(rasters[0])
        if channels == "distance":  # a heat map: many shades, brightest on the lines
            assert len(np.unique(tile.reshape(-1, 3), axis=0)) > 20
            on_line = tile[::-1][rasters[0, 0] == 0].astype(int)
            assert len(on_line) and (on_line == on_line[0]).all()  # one colour at distance 0...
            assert on_line[0].sum() == tile.astype(int).sum(axis=2).max()  # ...the brightest
        else:  # line pixels coloured by orientation, the rest background
            assert np.array_equal((tile != (40, 40, 40)).any(axis=2)[::-1], rasters[0].any(axis=0))
            assert len(np.unique(tile.reshape(-1, 3), axis=0)) >= 3  # two orientations + background


def test_one_colour_key_whatever_the_role():
    """A class has its key colour as the base raster and as an overlay (over an empty base)."""
    hd = np.zeros((3, 20, 40), np.uint8)
    hd[0, 5, 5] = hd[1, 10, 10] = hd[2, 15, 15] = 1
    empty = np.zeros((4, 20, 40), np.uint8)
    as_base = render_sample(hd)[::-1]
    as_overlay = render_sample(empty, hd)[::-1]
    for c, name in enumerate(CLASSES):
        row, col = 5 + 5 * c, 5 + 5 * c
        assert tuple(as_base[row, col]) == HD_CLASS_BGR[name]
        expected = (0.3 * np.array(BACKGROUND_BGR) + 0.7 * np.array(HD_CLASS_BGR[name])).astype(np.uint8)
        assert tuple(as_overlay[row, col]) == tuple(expected)


def test_png_errors(tmp_path):
    raster = rasterize(left_road_map(), [0, 0, 0])
    with pytest.raises(ConfigError, match="do not match"):
        save_raster_png(tmp_path / "x.png", raster, range_m=(60, 30), resolution=0.3)
    with pytest.raises(ConfigError, match="do not match"):
        save_raster_png(tmp_path / "x.png", raster, grid=EgoGrid.make((60, 30), 0.3))
    with pytest.raises(ConfigError, match="overlay"):
        save_raster_png(tmp_path / "x.png", raster, overlay=np.zeros((1, 1, 10, 10), np.uint8))
    with pytest.raises(ConfigError, match="channel names"):
        save_raster_png(tmp_path / "x.png", raster, channel_names=["a", "b"])
    assert not any(tmp_path.iterdir())
