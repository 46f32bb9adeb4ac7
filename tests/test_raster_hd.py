"""HD ground-truth rasteriser on hand-made maps: channel order, instances, directions, alignment with SD."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import pytest
from conftest import AV2_LOG

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError, HDMapError, PoseError
from sdprior.grid import EgoGrid, RasterSpec
from sdprior.raster import FarPoseWarning, HDRaster, rasterize, rasterize_hdmap
from sdprior.raster.hd import hd_index
from sdprior.store import SDMap

H, W = 200, 400  # 120 x 60 m at 0.3 m


@dataclass(eq=False)
class TinyHDMap:
    """Minimal HD map: the interface rasterize_hdmap reads (hashed by identity, as real maps are)."""

    class_lines: dict[str, list[np.ndarray]] = field(default_factory=dict)
    bounds: tuple[float, float, float, float] | None = None
    city: str = "test"


def hline(y: float, x0: float = -200, x1: float = 200) -> np.ndarray:
    return np.array([[x0, y], [x1, y]], float)


def square(cx: float, cy: float, half: float) -> np.ndarray:
    return np.array(
        [
            [cx - half, cy - half],
            [cx + half, cy - half],
            [cx + half, cy + half],
            [cx - half, cy + half],
            [cx - half, cy - half],
        ]
    )


def lit_rows(plane):
    return np.flatnonzero(plane.any(axis=1))


def sample_map() -> TinyHDMap:
    return TinyHDMap(
        {
            "divider": [hline(10.0), hline(-20.0, x1=-210.0 + 5), hline(-5.0)],  # the second is out of view
            "ped_crossing": [square(30.0, 0.0, 3.0)],
            "boundary": [hline(-12.0)],
        }
    )


def test_channels_in_order_divider_ped_crossing_boundary():
    assert CLASSES == ("divider", "ped_crossing", "boundary")
    result = rasterize_hdmap(sample_map(), [0, 0, 0])
    assert isinstance(result, HDRaster) and result.instances is None and result.directions is None
    raster = result.semantic
    assert raster.shape == (1, 3, H, W) and raster.dtype == np.uint8 and set(np.unique(raster)) == {0, 1}
    divider, crossing, boundary = raster[0]
    assert set(lit_rows(divider)) <= set(range(79, 88)) | set(range(129, 138))  # y = -5 and +10 m
    assert divider[133].all() and divider[83].all()
    crossing_cols = np.flatnonzero(crossing.any(axis=0))
    assert crossing_cols.min() >= 287 and crossing_cols.max() <= 313  # x = 27..33 m -> columns 290..310
    assert crossing[90:110, 290].all()  # the outline's left edge (closed polygon, first point repeated)
    assert not crossing[95:105, 296:304].any()  # an outline, not filled
    assert set(lit_rows(boundary)) <= set(range(55, 65)) and boundary[60].all()


def test_instance_ids_are_distinct_per_polyline_within_the_patch():
    result = rasterize_hdmap(sample_map(), [0, 0, 0], instances=True)
    assert isinstance(result, HDRaster) and result.directions is None
    ids = result.instances
    assert ids.shape == (1, 3, H, W) and ids.dtype == np.int32
    # two dividers reach the patch (the out-of-view one gets no id): ids 1 and 2 in map order
    assert set(np.unique(ids[0, 0])) == {0, 1, 2}
    assert np.all(ids[0, 0, 133] == 1) and np.all(ids[0, 0, 83] == 2)
    assert set(np.unique(ids[0, 1])) == {0, 1} and set(np.unique(ids[0, 2])) == {0, 1}
    assert np.array_equal(ids > 0, result.semantic > 0)


@pytest.mark.parametrize(
    ("heading", "yaw", "expected"), [(0.0, 0.0, {1, 19}), (90.0, 0.0, {10, 28}), (90.0, 60.0, {4, 22})]
)
def test_direction_masks_on_known_headings(heading, yaw, expected):
    theta = np.radians(heading)
    line = np.array([[-150 * np.cos(theta), -150 * np.sin(theta)], [150 * np.cos(theta), 150 * np.sin(theta)]])
    result = rasterize_hdmap(TinyHDMap({"divider": [line]}), [0, 0, yaw], directions=True)
    directions = result.directions
    assert directions.shape == (1, 37, H, W) and directions.dtype == np.uint8
    lit = {int(k) for k in np.flatnonzero(directions[0, 1:].reshape(36, -1).any(axis=1)) + 1}
    assert lit == expected
    line_pixels = result.semantic[0].max(axis=0) > 0
    assert np.array_equal(directions[0, 0] == 1, ~line_pixels)  # channel 0 is background
    for k in expected:
        assert np.array_equal(directions[0, k] > 0, line_pixels)


def test_hd_and_sd_share_the_engine_pixel_for_pixel():
    lines = [hline(3.0), np.array([[-40.0, -30.0], [10.0, 5.0], [50.0, 40.0]])]
    poses = np.array([[0, 0, 0], [5, -3, 33.0]])
    hd = rasterize_hdmap(TinyHDMap({"boundary": lines}), poses).semantic
    sd = rasterize(SDMap.from_lines(lines), poses)
    assert np.array_equal(hd[:, 2], sd[:, 0]) and not hd[:, :2].any()


def test_hd_ranges_and_thickness():
    hd = rasterize_hdmap(sample_map(), [0, 0, 0], range_m=(60, 30), resolution=0.15, thickness_px=2).semantic
    assert hd.shape == (1, 3, 200, 400)
    rows = lit_rows(hd[0, 2])  # boundary at y = -12 m -> row (15 - 12) / 0.15 = 20
    assert rows.min() >= 17 and rows.max() <= 22


def test_index_is_cached_per_map_object():
    hdmap = sample_map()
    assert hd_index(hdmap) is hd_index(hdmap)
    assert not rasterize_hdmap(hdmap, [0, 0, 0]).semantic[0, 0, 166].any()
    hdmap.class_lines["divider"].append(hline(20.0))  # a changed map is re-indexed
    assert rasterize_hdmap(hdmap, [0, 0, 0]).semantic[0, 0, 166].all()


def test_far_poses_warn_and_are_empty():
    hdmap = sample_map()
    hdmap.bounds = (-200.0, -50.0, 200.0, 50.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = rasterize_hdmap(hdmap, [[0, 0, 0], [5000, 0, 0]], instances=True, directions=True)
    assert sum(issubclass(w.category, FarPoseWarning) for w in caught) == 1
    assert result.semantic[0].any() and not result.semantic[1].any() and not result.instances[1].any()
    assert np.all(result.directions[1, 0] == 1) and not result.directions[1, 1:].any()


def test_errors():
    with pytest.raises(HDMapError, match="class_lines"):
        rasterize_hdmap(object(), [0, 0, 0])
    with pytest.raises(HDMapError, match=r"\(K, 2\)"):
        rasterize_hdmap(TinyHDMap({"divider": [np.zeros(4)]}), [0, 0, 0])
    with pytest.raises(PoseError, match="row 1"):
        rasterize_hdmap(sample_map(), [[0, 0, 0], [np.nan, 0, 0]])


def test_grid_and_spec_objects_give_the_plain_keywords_rasters():
    poses = np.array([[0, 0, 0], [5, -3, 33.0]])
    plain = rasterize_hdmap(
        sample_map(), poses, range_m=(60, 30), resolution=0.15, thickness_m=0.45, instances=True, directions=True
    )
    grid = EgoGrid.make((60, 30), 0.15)
    spec = RasterSpec.make((60, 30), 0.15, thickness_m=0.45)
    for result in (
        rasterize_hdmap(sample_map(), poses, thickness_m=0.45, instances=True, directions=True, grid=grid),
        rasterize_hdmap(sample_map(), poses, instances=True, directions=True, spec=spec),
        rasterize_hdmap(sample_map(), poses, instances=True, directions=True, spec=spec, grid=grid),
    ):
        for name in ("semantic", "instances", "directions"):
            assert np.array_equal(getattr(result, name), getattr(plain, name)), name
    assert plain.semantic.any()
    eight = rasterize_hdmap(sample_map(), poses, directions=True, spec=RasterSpec(n_direction_classes=8))
    assert eight.directions.shape == (2, 9, H, W)
    with pytest.raises(ConfigError, match="resolution=0.2 conflicts with the grid"):
        rasterize_hdmap(sample_map(), poses, resolution=0.2, grid=grid)
    with pytest.raises(ConfigError, match="conflicts with the grid of the spec"):
        rasterize_hdmap(sample_map(), poses, spec=spec, grid=EgoGrid())
    with pytest.raises(ConfigError, match="thickness_px=4 conflicts with the spec"):
        rasterize_hdmap(sample_map(), poses, thickness_px=4, spec=spec)


def test_an_hd_map_source_path_is_read():
    from sdprior.hdmap import load_hdmap
    from sdprior.poses.av2 import AV2Log

    poses = AV2Log(AV2_LOG).poses[[0, 1000]]
    from_path = rasterize_hdmap(AV2_LOG, poses)
    assert isinstance(from_path, HDRaster) and from_path.semantic.any()
    assert np.array_equal(from_path.semantic, rasterize_hdmap(load_hdmap(AV2_LOG), poses).semantic)
    assert np.array_equal(from_path.semantic, rasterize_hdmap(str(AV2_LOG), poses).semantic)


# -- instance ids follow the visible pieces (as clipping a polyline to the patch makes them) -----------


def _boundary_ids(lines):
    from sdprior.hdmap.model import HDMap

    hdmap = HDMap(class_lines={"boundary": lines}, lane_centerlines=(), bounds=(-200.0, -200.0, 200.0, 200.0))
    ids = rasterize_hdmap(hdmap, [[0.0, 0.0, 0.0]], range_m=(60, 30), resolution=0.3, instances=True).instances
    return ids[0, 2]


def test_a_polyline_that_leaves_and_reenters_the_patch_is_two_instances():
    # a U: from inside (x = -20) forward, out through the front edge (x = 30) and back in at y = +10
    u = np.array([[-20.0, -10.0], [40.0, -10.0], [40.0, 10.0], [-20.0, 10.0]])
    assert sorted(np.unique(_boundary_ids([u])).tolist()) == [0, 1, 2]


def test_a_ring_crossing_the_patch_edge_is_one_instance_per_visible_piece():
    # a closed ring whose first vertex is inside the patch and that leaves it once: one visible piece
    ring = np.array([[0.0, -5.0], [40.0, -5.0], [40.0, 5.0], [0.0, 5.0], [0.0, -5.0]])
    assert sorted(np.unique(_boundary_ids([ring])).tolist()) == [0, 1]
    inside = ring * [0.5, 1.0]  # wholly inside: one instance
    assert sorted(np.unique(_boundary_ids([inside])).tolist()) == [0, 1]
