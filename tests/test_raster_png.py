"""Raster pictures: written atomically, readable, oriented with left (+y) up and forward (+x) right."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sdprior.raster.grid import RasterConfigError
from sdprior.raster.png import render_sample, save_raster_png
from sdprior.raster.sd import rasterize
from sdprior.store import SDMap


def left_road_map() -> SDMap:
    # a road 15 m to the left of an east-facing ego at the origin, and one ahead crossing the patch
    return SDMap.from_lines(
        [np.array([[-200.0, 15.0], [200.0, 15.0]]), np.array([[40.0, -100.0], [40.0, 100.0]])], ["road", "link"]
    )


def test_png_is_written_and_shows_left_up(tmp_path):
    poses = np.array([[0.0, 0.0, 0.0]])
    raster = rasterize(left_road_map(), poses, channels="category")
    out = save_raster_png(tmp_path / "preview.png", raster, poses, title="test")
    image = cv2.imread(str(out))
    assert image is not None and image.ndim == 3 and image.shape[1] >= 400
    assert [p.name for p in tmp_path.iterdir()] == ["preview.png"]  # no temporary file left behind


def test_picture_orientation_left_up_forward_right():
    raster = rasterize(left_road_map(), [0.0, 0.0, 0.0], channels="category")[0]
    picture = render_sample(raster, scale=2)
    assert picture.shape == (400, 800, 3)
    road = np.all(picture == (235, 235, 235), axis=2)  # road colour
    link = np.all(picture == (255, 200, 0), axis=2)  # link colour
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
    for channels in ("distance", "direction"):
        picture = cv2.imread(
            str(save_raster_png(tmp_path / f"{channels}.png", rasterize(sdmap, poses, channels=channels), poses))
        )
        assert picture is not None and picture.std() > 0


def test_png_errors(tmp_path):
    raster = rasterize(left_road_map(), [0, 0, 0])
    with pytest.raises(RasterConfigError, match="do not match"):
        save_raster_png(tmp_path / "x.png", raster, range_m=(60, 30), resolution=0.3)
    with pytest.raises(RasterConfigError, match="overlay"):
        save_raster_png(tmp_path / "x.png", raster, overlay=np.zeros((1, 1, 10, 10), np.uint8))
    with pytest.raises(RasterConfigError, match="channel names"):
        save_raster_png(tmp_path / "x.png", raster, channel_names=["a", "b"])
    assert not any(tmp_path.iterdir())
