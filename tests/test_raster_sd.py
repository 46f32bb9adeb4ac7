"""SD-prior rasteriser on hand-made maps: layout, orientation, channel modes, noise, errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sdprior.errors import ConfigError, PoseError, SdpriorError
from sdprior.geometry import MAX_PIECE_M, SegmentIndex
from sdprior.grid import EgoGrid, PoseNoise, RasterSpec
from sdprior.raster import FarPoseWarning, rasterize
from sdprior.raster.sd import sd_index
from sdprior.store import SDMap

# 120 x 60 m at 0.3 m: H = 200 rows (lateral), W = 400 columns (forward); the ego sits between rows
# 99/100 and columns 199/200.
H, W = 200, 400


def hand_map(lines, categories=None, clip_bounds=None) -> SDMap:
    return SDMap.from_lines([np.asarray(line, float) for line in lines], categories, clip_bounds=clip_bounds)


def lit_rows(raster: np.ndarray) -> np.ndarray:
    return np.flatnonzero(raster.any(axis=1))


def lit_cols(raster: np.ndarray) -> np.ndarray:
    return np.flatnonzero(raster.any(axis=0))


def test_line_along_heading_lights_the_centre_rows_across_all_columns():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    raster = rasterize(sdmap, [0, 0, 0])
    assert raster.shape == (1, 1, H, W) and raster.dtype == np.uint8
    assert set(np.unique(raster)) == {0, 1}
    plane = raster[0, 0]
    assert plane[99].all() and plane[100].all()
    rows = lit_rows(plane)
    # OpenCV's 5 px line is 6 px wide (half-width 3 for odd thickness), centred on the row boundary 99|100;
    # its round joints are centred on whole pixels, which can add one row on one side
    assert rows.min() >= 96 and rows.max() <= 103
    assert abs((99 - rows.min()) - (rows.max() - 100)) <= 1
    assert plane[97:103].all()


def test_line_along_left_axis_lights_the_centre_columns():
    sdmap = hand_map([[(0, -200), (0, 200)]])
    plane = rasterize(sdmap, [0, 0, 0])[0, 0]
    assert plane[:, 199].all() and plane[:, 200].all()
    cols = lit_cols(plane)
    assert cols.min() >= 196 and cols.max() <= 203


def test_road_north_of_a_north_facing_ego_appears_ahead():
    # ego at the origin heading north (yaw 90); a road running north from 10 m ahead
    sdmap = hand_map([[(0, 10), (0, 200)]])
    plane = rasterize(sdmap, [0, 0, 90])[0, 0]
    assert plane[99, 240:].all() and plane[100, 240:].all()  # ahead = large columns, centre rows
    assert not plane[:, :225].any()  # nothing behind or under the ego (10 m = 33 px ahead of column 200)
    assert lit_rows(plane).min() >= 96 and lit_rows(plane).max() <= 103


def test_point_to_the_left_lands_at_rows_above_half():
    # heading north, west is to the left: a north-south road 15 m west is at ego y = +15 m
    sdmap = hand_map([[(-15, -200), (-15, 200)]])
    plane = rasterize(sdmap, [0, 0, 90])[0, 0]
    rows = lit_rows(plane)
    assert rows.min() > H // 2 and plane[149].all() and plane[150].all()  # (15 + 30) / 0.3 = 150
    # and the mirror case: a road 15 m east is to the right, rows below half
    east = rasterize(hand_map([[(15, -200), (15, 200)]]), [0, 0, 90])[0, 0]
    assert lit_rows(east).max() < H // 2 and east[49].all() and east[50].all()


def test_single_pose_and_torch_like_inputs_are_accepted():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    single = rasterize(sdmap, (0.0, 0.0, 0.0))
    batch = rasterize(sdmap, [[0.0, 0.0, 0.0]])
    assert single.shape == (1, 1, H, W) and np.array_equal(single, batch)


def test_category_channels_follow_categories_order():
    lines = [[(-200, 10), (200, 10)], [(-200, 0), (200, 0)], [(-200, -10), (200, -10)], [(-200, 20), (200, 20)]]
    sdmap = hand_map(lines, ["special", "road", "link", "service"])
    raster = rasterize(sdmap, [0, 0, 0], channels="category")
    assert raster.shape == (1, 4, H, W)
    # rows of y = 0, -10, +10, +20 m: (y + 30) / 0.3
    for channel, row in zip(range(4), (100, 66, 133, 166)):
        rows = lit_rows(raster[0, channel])
        assert rows.min() >= row - 4 and rows.max() <= row + 4, (channel, rows)
    skeleton = rasterize(sdmap, [0, 0, 0])
    assert np.array_equal(skeleton[0, 0], raster[0].max(axis=0))


@pytest.mark.parametrize(
    ("line_heading", "yaw", "n_classes", "expected"),
    [
        (0, 0, 36, {0, 18}),
        (120, 30, 36, {9, 27}),
        (45, 0, 8, {1, 5}),
        (90, 180, 36, {27, 9}),
        (6, 0, 36, {1, 19}),
        (4, 0, 36, {0, 18}),
    ],
)
def test_direction_classes_on_known_headings(line_heading, yaw, n_classes, expected):
    theta = np.radians(line_heading)
    direction = np.array([np.cos(theta), np.sin(theta)])
    sdmap = hand_map([np.stack([-150 * direction, 150 * direction])])
    raster = rasterize(sdmap, [0, 0, yaw], channels="direction", n_direction_classes=n_classes)
    assert raster.shape == (1, n_classes, H, W)
    lit = {int(k) for k in np.flatnonzero(raster[0].reshape(n_classes, -1).any(axis=1))}
    assert lit == expected
    # both planes mark the same pixels as the skeleton
    skeleton = rasterize(sdmap, [0, 0, yaw])[0, 0]
    for k in expected:
        assert np.array_equal(raster[0, k], skeleton)


def test_distance_mode_values():
    sdmap = hand_map([[(-200, 0), (200, 0)], [(-200, 35), (200, 35)]])
    raster = rasterize(sdmap, [0, 0, 0], channels="distance", max_distance_m=10.0)
    assert raster.shape == (1, 1, H, W) and raster.dtype == np.float32
    column = raster[0, 0, :, 200]
    centre_y = EgoGrid().row_y()  # ego y of each row's pixel centre
    expected = np.minimum(np.minimum(np.abs(centre_y), np.abs(centre_y - 35.0)), 10.0)
    assert min(column[99], column[100]) == 0.0  # on the line
    assert np.abs(column - expected).max() <= 0.3 + 1e-6  # within a pixel (the 1-px skeleton)
    assert column[110] == pytest.approx(3.15, abs=0.3)  # 3.15 m from the line
    # the line 35 m to the left lies outside the 60 m wide patch but still shapes its edge
    assert column[199] == pytest.approx(35 - 29.85, abs=0.3)
    assert np.isclose(raster.max(), 10.0)


def test_thickness_m_converts_to_pixels():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    assert np.array_equal(rasterize(sdmap, [0, 0, 0], thickness_m=3.0), rasterize(sdmap, [0, 0, 0], thickness_px=10))
    thin = rasterize(sdmap, [0, 0, 0], thickness_px=1)[0, 0]
    thick = rasterize(sdmap, [0, 0, 0], thickness_m=3.0)[0, 0]
    assert len(lit_rows(thin)) <= 2 and 9 <= len(lit_rows(thick)) <= 12


def test_noise_is_reproducible_per_sample_regardless_of_batch():
    sdmap = hand_map([[(-200, 0), (200, 0)], [(0, -200), (0, 200)], [(-100, -100), (100, 100)]])
    poses = np.array([[0, 0, 0], [5, 3, 40], [-4, 2, 100], [1, 1, -30]], float)
    kwargs = dict(noise_xy_m=2.0, noise_yaw_deg=3.0, seed=7)
    full = rasterize(sdmap, poses, sample_indices=[10, 11, 12, 13], **kwargs)
    alone = rasterize(sdmap, poses[2:3], sample_indices=[12], **kwargs)
    shuffled = rasterize(sdmap, poses[[3, 2]], sample_indices=[13, 12], **kwargs)
    assert (
        np.array_equal(full[2], alone[0])
        and np.array_equal(full[2], shuffled[1])
        and np.array_equal(full[3], shuffled[0])
    )
    assert np.array_equal(full, rasterize(sdmap, poses, sample_indices=[10, 11, 12, 13], **kwargs))
    clean = rasterize(sdmap, poses)
    other_seed = rasterize(sdmap, poses, sample_indices=[10, 11, 12, 13], noise_xy_m=2.0, noise_yaw_deg=3.0, seed=8)
    assert not np.array_equal(full, clean) and not np.array_equal(full, other_seed)
    # default indices are arange(N): row 0 of a batch is sample 0
    assert np.array_equal(rasterize(sdmap, poses[:1], **kwargs), rasterize(sdmap, poses, **kwargs)[:1])


def test_the_seed_matters_only_with_noise():
    sdmap = hand_map([[(-200, 0), (200, 0)], [(-100, -100), (100, 100)]])
    poses = [[0, 0, 0], [3, 1, 20]]
    clean = rasterize(sdmap, poses)
    # zero noise: the seed is not used and the poses are drawn as given
    assert np.array_equal(rasterize(sdmap, poses, seed=3), clean)
    assert np.array_equal(rasterize(sdmap, poses, seed=3, sample_indices=[7, 8]), clean)
    # with noise: two seeds move the poses differently
    three = rasterize(sdmap, poses, noise_xy_m=1.0, noise_yaw_deg=2.0, seed=3)
    four = rasterize(sdmap, poses, noise_xy_m=1.0, noise_yaw_deg=2.0, seed=4)
    assert not np.array_equal(three, clean) and not np.array_equal(three, four)


def test_far_poses_warn_once_and_are_empty():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    poses = [[0, 0, 0], [10_000, 0, 0], [0, -9_000, 45]]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        raster = rasterize(sdmap, poses)
    far = [w for w in caught if issubclass(w.category, FarPoseWarning)]
    assert len(far) == 1 and "2 of 3 poses" in str(far[0].message)
    assert raster[0].any() and not raster[1:].any()


def test_far_check_uses_the_clip_box_when_known():
    # the clip box ends at x = 100: a pose beyond it has no map data, even where lines would be near
    sdmap = hand_map([[(-200, 0), (200, 0)]], clip_bounds=(-200, -50, 100, 50))
    with pytest.warns(FarPoseWarning, match="clip box"):
        raster = rasterize(sdmap, [[0, 0, 0], [150, 0, 0]])
    assert raster[0].any() and not raster[1].any()
    with pytest.warns(FarPoseWarning):
        distance = rasterize(sdmap, [[150, 0, 0]], channels="distance")
    assert np.all(distance == 10.0)


def test_nan_pose_error_names_the_row():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    with pytest.raises(PoseError, match="row 2"):
        rasterize(sdmap, [[0, 0, 0], [1, 1, 1], [0, np.nan, 0]])
    with pytest.raises(PoseError, match="row 0"):
        rasterize(sdmap, [np.inf, 0, 0])


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (dict(range_m=(100, 60), resolution=0.7), ConfigError, "whole number"),
        (dict(range_m=(120, -60)), ConfigError, "positive"),
        (dict(channels="colour"), ConfigError, "channels: unknown mode 'colour'"),
        (dict(thickness_px=0), ConfigError, "thickness"),
        (dict(thickness_m=-1.0), ConfigError, "thickness_m"),
        (dict(channels="direction", n_direction_classes=0), ConfigError, "n_direction_classes"),
        (dict(channels="direction", n_direction_classes="many"), ConfigError, "n_direction_classes"),
        (dict(channels="distance", max_distance_m=None), ConfigError, "max_distance_m"),
        (dict(noise_yaw_deg="x"), ConfigError, "noise_yaw_deg"),
        (dict(noise_xy_m=-1.0), ConfigError, "noise_xy_m"),
        (dict(sample_indices=[0, 1]), PoseError, "sample_indices"),
        (dict(seed=-1, noise_xy_m=1.0), ConfigError, "seed"),
        (dict(spec=RasterSpec(), range_m=(60, 30)), ConfigError, "range_m=.* conflicts with the spec"),
        (dict(spec=RasterSpec(), thickness_m=3.0), ConfigError, "thickness_m=3.0 conflicts"),
        (dict(spec=RasterSpec(), channels="category"), ConfigError, "channels='category' conflicts"),
        (dict(noise=PoseNoise(1.0), seed=2), ConfigError, "seed=2 conflicts with the noise"),
        (dict(spec=EgoGrid()), ConfigError, "spec must be a RasterSpec"),
    ],
)
def test_invalid_settings_raise_one_line_errors(kwargs, error, message):
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    with pytest.raises(error, match=message) as info:
        rasterize(sdmap, [0, 0, 0], **kwargs)
    assert isinstance(info.value, SdpriorError) and "\n" not in str(info.value)


def test_a_map_that_is_neither_an_sd_map_nor_a_path(tmp_path):
    with pytest.raises(ConfigError, match="sdmap must be an SDMap .* got dict"):
        rasterize({"lines": []}, [0, 0, 0])
    with pytest.raises(SdpriorError, match="not found"):
        rasterize(tmp_path / "missing.parquet", [0, 0, 0])


@pytest.mark.parametrize("shape", [(3, 2), (2, 3, 1), (4,)])
def test_wrong_pose_shapes_raise(shape):
    with pytest.raises(PoseError, match="shape"):
        rasterize(hand_map([[(-200, 0), (200, 0)]]), np.zeros(shape))


def test_resolution_ranges_give_integer_shapes():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    assert rasterize(sdmap, [0, 0, 0], range_m=(60, 30), resolution=0.15).shape == (1, 1, 200, 400)
    assert rasterize(sdmap, [0, 0, 0], range_m=(240, 60), resolution=0.3).shape == (1, 1, 200, 800)
    # 0.1 m steps are not exact in binary floating point: accepted within 1e-6 pixels
    assert rasterize(sdmap, [0, 0, 0], range_m=(0.9, 0.3), resolution=0.1).shape == (1, 1, 3, 9)


def test_empty_map_and_empty_batch():
    empty = SDMap.from_lines([])
    assert not rasterize(empty, [[0, 0, 0], [5, 5, 5]]).any()
    assert rasterize(hand_map([[(-200, 0), (200, 0)]]), np.zeros((0, 3))).shape == (0, 1, H, W)


def test_index_is_built_once_per_map_and_long_segments_are_split():
    sdmap = hand_map([[(-1000, 0), (1000, 0)]])
    first = sd_index(sdmap)
    assert isinstance(first, SegmentIndex)
    rasterize(sdmap, [0, 0, 0])
    assert sd_index(sdmap) is first
    lengths = np.hypot(*(first.ends - first.starts).T)
    assert lengths.max() <= MAX_PIECE_M + 1e-9 and lengths.sum() == pytest.approx(2000.0)  # a 2 km segment, cut
    other = hand_map([[(-1000, 0), (1000, 0)]])
    assert sd_index(other) is not first


def test_spec_and_noise_objects_give_the_plain_keywords_arrays():
    sdmap = hand_map(
        [[(-200, 0), (200, 0)], [(0, -200), (0, 200)], [(-100, -100), (100, 100)]], ["road", "link", "service"]
    )
    poses = np.array([[0, 0, 0], [5, 3, 40], [-4, 2, 100]], float)
    plain = dict(range_m=(60, 30), resolution=0.15, thickness_m=0.6, noise_xy_m=1.5, noise_yaw_deg=2.0, seed=5)
    spec = RasterSpec.make((60, 30), 0.15, thickness_m=0.6, channels="category")
    noise = PoseNoise(1.5, 2.0, 5)
    expected = rasterize(sdmap, poses, channels="category", sample_indices=[4, 5, 6], **plain)
    assert expected.any()
    assert np.array_equal(rasterize(sdmap, poses, sample_indices=[4, 5, 6], spec=spec, noise=noise), expected)
    # plain values that agree with the objects are accepted
    again = rasterize(sdmap, poses, range_m=(60, 30), seed=5, sample_indices=[4, 5, 6], spec=spec, noise=noise)
    assert np.array_equal(again, expected)
    for channels in ("direction", "distance"):
        spec = RasterSpec.make(channels=channels, n_direction_classes=8, max_distance_m=5.0)
        assert np.array_equal(
            rasterize(sdmap, poses, spec=spec),
            rasterize(sdmap, poses, channels=channels, n_direction_classes=8, max_distance_m=5.0),
        )


def test_a_raster_takes_its_shape_and_dtype_from_the_spec():
    sdmap = hand_map([[(-200, 0), (200, 0)]])
    for channels in ("skeleton", "category", "direction", "distance"):
        spec = RasterSpec.make((60, 30), 0.3, channels=channels)
        raster = rasterize(sdmap, [0, 0, 0], spec=spec)
        assert raster.shape == (1, spec.n_channels, *spec.grid.shape) and raster.dtype == spec.dtype


def test_maps_without_weak_references_are_rasterised_uncached():
    class Lines:
        __slots__ = ("lines",)  # neither weak-referenceable nor carrying category / clip box

        def __init__(self, lines):
            self.lines = lines

    plain = Lines([np.array([[-200.0, 0.0], [200.0, 0.0]])])
    assert sd_index(plain) is not sd_index(plain)  # rebuilt each time, still correct
    assert np.array_equal(rasterize(plain, [0, 0, 0]), rasterize(hand_map(plain.lines), [0, 0, 0]))


def test_the_cache_entry_goes_with_its_map():
    import gc
    import weakref

    from sdprior.raster import maps

    sdmap = hand_map([[(-200, 0), (200, 0)]])
    sd_index(sdmap)
    assert sdmap in maps._INDEXES
    entries, ref = len(maps._INDEXES), weakref.ref(sdmap)
    del sdmap
    gc.collect()
    assert ref() is None and len(maps._INDEXES) < entries  # the index does not keep its map alive
