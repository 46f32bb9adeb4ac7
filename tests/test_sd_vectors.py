"""SD patches as vectors with OSM attributes: drawn they are the raster (real Boston and PIT stores, through
`sdprior rasterize --vectors`), clipping at the patch edges, the vocabulary, oneway in the drawing direction,
tokens (resampling, splitting, cap), pose perturbation against a re-drawn raster, `sdprior cache --sd-vectors`
with CacheDataset, and bad inputs as one line with nothing written."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import geopandas as gpd
import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import shapely
from conftest import assert_no_leftovers, assert_one_line_error, run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from sdprior.cache import CacheDataset, verify_cache
from sdprior.errors import CacheError, ConfigError, InputFileError
from sdprior.grid import EgoGrid, PoseNoise, RasterSpec
from sdprior.osm.categories import CATEGORY_OF
from sdprior.raster import rasterize
from sdprior.raster.poses import poses_along_lines
from sdprior.store import SDMap, load_sdmap, write_sdmap_store
from sdprior.vectors import VECTORS_ATTR, read_vectors
from sdprior.vectors.sd import (
    SD_ATTRIBUTES,
    SD_VOCABULARY,
    SD_VOCABULARY_VERSION,
    MarginWarning,
    decode_attribute,
    encode_attribute,
    label_codes,
    margin_needed,
    perturb_points,
    perturb_vectors,
    rasterize_vectors,
    reverse_pieces,
    sd_patch_vectors,
    sd_tokens,
)

RANGE, RES = (60.0, 30.0), 0.3
SPEC = RasterSpec.make(RANGE, RES, 5, channels="category")
GRID = SPEC.grid
ONEWAY = SD_ATTRIBUTES.index("oneway")


def _within_one_pixel(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Share of a's lit pixels with a lit pixel of b within 1 px (8-neighbourhood), and the other way."""
    a = a.reshape(-1, *a.shape[-2:]).astype(np.uint8)
    b = b.reshape(-1, *b.shape[-2:]).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    grown_a = np.stack([cv2.dilate(x, kernel) for x in a])
    grown_b = np.stack([cv2.dilate(x, kernel) for x in b])
    return float((a & grown_b).sum() / max(a.sum(), 1)), float((b & grown_a).sum() / max(b.sum(), 1))


def _poses_csv(path: Path, poses: np.ndarray, ids: list[str] | None = None) -> Path:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["x", "y", "yaw_deg"] + (["sample_id"] if ids else []))
        for k, pose in enumerate(poses.tolist()):
            writer.writerow([repr(v) for v in pose] + ([ids[k]] if ids else []))
    return path


def _patches_of_file(frame: gpd.GeoDataFrame) -> list[tuple[list[np.ndarray], np.ndarray]]:
    """Per sample of the file (in its order), its pieces and attribute codes, as read back."""
    out = []
    for sid in frame.attrs[VECTORS_ATTR]["sample_ids"]:
        rows = frame[frame["sample_id"] == sid]
        pieces = [shapely.get_coordinates(g) for g in rows.geometry.array]
        codes = np.stack([rows[f"{n}_code"].to_numpy(np.int64) for n in SD_ATTRIBUTES], axis=1)
        out.append((pieces, codes.reshape(len(pieces), len(SD_ATTRIBUTES))))
    return out


# -- drawn, the vectors are the raster --------------------------------------------------------------------


@pytest.mark.parametrize("which", ["boston", "pit"])
def test_rasterize_vectors_drawn_are_the_raster(which, boston_store, pit_store, tmp_path, capsys):
    store = boston_store if which == "boston" else pit_store
    sdmap = load_sdmap(store)
    poses = poses_along_lines(sdmap.lines, 12, seed=5)
    poses_file = _poses_csv(tmp_path / "poses.csv", poses)
    noise = ["--noise-xy", "1.5", "--noise-yaw", "2", "--seed", "3"]
    status, out, err = run_cli(
        capsys, "rasterize", "--sdmap", store, "--poses", poses_file, "--range", "60x30", "--res", RES,
        "--channels", "category", *noise, "--out", tmp_path / "r.npy", "--vectors", tmp_path / "v.parquet",
    )  # fmt: skip
    assert status == 0, err
    assert "SD pieces" in out
    raster = np.load(tmp_path / "r.npy")
    frame = read_vectors(tmp_path / "v.parquet", "sd")
    assert frame.attrs[VECTORS_ATTR]["sample_ids"] == [str(i) for i in range(12)]  # no ids in the file
    drawn = rasterize_vectors(_patches_of_file(frame), SPEC)
    assert raster.sum() > 1000
    there, back = _within_one_pixel(raster, drawn)
    assert there >= 0.99 and back >= 0.99, (there, back)
    # the same through the library, and the city geometry is the store's own lines
    library = sd_patch_vectors(sdmap, poses, GRID, PoseNoise(1.5, 2.0, 3))
    assert sum(len(p) for p, _ in library) == len(frame)
    city = shapely.get_coordinates(frame["geometry_city"].array)
    assert np.max(shapely.distance(shapely.points(city), shapely.union_all(sdmap.geometry))) < 1e-6


def test_the_file_carries_raw_and_code_attributes(boston_store, tmp_path, capsys):
    sdmap = load_sdmap(boston_store)
    poses = poses_along_lines(sdmap.lines, 4, seed=2)
    ids = ["a", "b", "c", "d"]
    path = tmp_path / "v.parquet"
    status, _, err = run_cli(
        capsys, "rasterize", "--sdmap", boston_store, "--poses", _poses_csv(tmp_path / "p.csv", poses, ids),
        "--range", "60x30", "--res", RES, "--vectors", path,
    )  # fmt: skip
    assert status == 0, err
    raw = gpd.read_parquet(path)  # plain GeoPandas reads it
    assert raw.attrs[VECTORS_ATTR]["sample_ids"] == ids
    assert raw.attrs[VECTORS_ATTR]["vocabulary_version"] == SD_VOCABULARY_VERSION
    for column in ("sample_id", "class", "geometry", "highway", "oneway", "lanes", "layer", "bridge", "tunnel"):
        assert column in raw.columns
    assert set(raw["class"]) <= {"road", "link", "special", "service"}
    assert set(raw["oneway"].dropna()) <= {"forward", "backward", "both"}
    for name in SD_ATTRIBUTES:  # codes and raw values agree
        source = raw["class"] if name == "category" else raw[name]
        values = [None if pd.isna(v) else v for v in source]
        codes = label_codes(name, values) if name in ("category", "oneway") else encode_attribute(name, values)
        assert np.array_equal(codes, raw[f"{name}_code"].to_numpy(np.int64)), name
    with pytest.raises(InputFileError, match="unknown class"):
        read_vectors(path, "gt")  # SD categories are not HD classes


def test_poses_without_ids_are_named_by_their_row(boston_store, tmp_path, capsys):
    sdmap = load_sdmap(boston_store)
    x, y, yaw = poses_along_lines(sdmap.lines, 1, seed=9)[0]
    far = f"--pose={x + 1e5},{y},0"  # no road there: a sample without rows still counts
    status, _, err = run_cli(
        capsys, "rasterize", "--sdmap", boston_store, f"--pose={x},{y},{yaw}", far,
        "--range", "60x30", "--res", RES, "--vectors", tmp_path / "v.parquet",
    )  # fmt: skip
    assert status == 0, err
    frame = read_vectors(tmp_path / "v.parquet", "sd")
    assert frame.attrs[VECTORS_ATTR]["sample_ids"] == ["0", "1"]
    assert set(frame["sample_id"]) == {"0"}


# -- clipping ----------------------------------------------------------------------------------------------


def _map(lines: list, oneway: list | None = None) -> SDMap:
    n = len(lines)
    geometry = np.empty(n, dtype=object)
    geometry[:] = [shapely.linestrings(np.asarray(line, dtype=float)) for line in lines]
    table = pa.table(
        {
            "highway": pa.array(["residential"] * n),
            "category": pa.array(["road"] * n),
            "oneway": pa.array(oneway or [None] * n, pa.string()),
            "lanes": pa.array([2] * n, pa.int16()),
            "layer": pa.array([None] * n, pa.int16()),
            "bridge": pa.array([None] * n, pa.string()),
            "tunnel": pa.array([None] * n, pa.string()),
        }
    )
    return SDMap(geometry, table, {"city": "custom"})


coordinate = st.floats(-60, 60, allow_nan=False)


def _clip_segment(a: np.ndarray, b: np.ndarray, hx: float, hy: float) -> tuple[float, float] | None:
    """The fractions (t0, t1) of segment a-b inside |x| <= hx, |y| <= hy (Liang-Barsky), or None."""
    d = b - a
    t0, t1 = 0.0, 1.0
    for p, q in ((-d[0], a[0] + hx), (d[0], hx - a[0]), (-d[1], a[1] + hy), (d[1], hy - a[1])):
        if p == 0:
            if q < 0:
                return None
        elif p < 0:
            t0 = max(t0, q / p)
        else:
            t1 = min(t1, q / p)
    return (t0, t1) if (t1 - t0) * np.hypot(*d) > 1e-9 else None


def _expected_pieces(line: np.ndarray, hx: float, hy: float) -> list[np.ndarray]:
    """The line cut to the box segment by segment, the parts that meet end to start chained into pieces."""
    pieces: list[list[np.ndarray]] = []
    joins = False  # the previous segment's part ends at its own end point, inside the box
    for a, b in zip(line[:-1], line[1:]):
        part = _clip_segment(a, b, hx, hy)
        if part is None:
            joins = False
            continue
        t0, t1 = part
        end = a + t1 * (b - a)
        if joins and t0 == 0.0:
            pieces[-1].append(end)
        else:
            pieces.append([a + t0 * (b - a), end])
        joins = t1 == 1.0
    return [np.array(p) for p in pieces]


@settings(max_examples=40)
@given(
    st.lists(st.tuples(coordinate, coordinate), min_size=2, max_size=6, unique=True),
    st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-180, 180)),
)
def test_clipping_keeps_what_lies_in_the_patch_in_its_direction(points, pose):
    from sdprior.geometry import resample_by_count

    line = np.asarray(points)
    pose = (pose[0] + 0.0137, pose[1] - 0.0071, pose[2] + 0.123)  # generic: no vertex exactly on the edge
    grid = EgoGrid(40.0, 20.0, 0.5)
    ((pieces, codes),) = sd_patch_vectors(_map([line]), np.array([pose]), grid)
    assert len(codes) == len(pieces)
    ego = perturb_points(line, pose)  # the ego frame of the pose: a rigid motion of the city frame
    expected = _expected_pieces(ego, 20.0, 10.0)
    assert len(pieces) == len(expected)
    for piece, want in zip(pieces, expected):  # the same stretch of road, in the same direction
        assert np.all(np.abs(piece[:, 0]) <= 20 + 1e-9) and np.all(np.abs(piece[:, 1]) <= 10 + 1e-9)
        assert np.allclose(resample_by_count(piece, 16), resample_by_count(want, 16), atol=1e-6)


# -- the vocabulary ---------------------------------------------------------------------------------------

#: version 1 of the vocabulary, written out: a code never changes meaning (append and bump the version)
V1 = {
    "category": ("unknown", "road", "link", "special", "service"),
    "highway": (
        "unknown", "other", "motorway", "trunk", "primary", "secondary", "tertiary", "unclassified",
        "residential", "motorway_link", "trunk_link", "primary_link", "secondary_link", "tertiary_link",
        "living_street", "pedestrian", "track", "bus_guideway", "escape", "raceway", "road", "busway", "service",
    ),
    "oneway": ("unknown", "forward", "backward", "both"),
    "lanes": ("unknown", "1", "2", "3", "4", "5", "6", "7", "8"),
    "layer": ("unknown", "-5", "-4", "-3", "-2", "-1", "0", "1", "2", "3", "4", "5"),
    "bridge": ("unknown", "yes", "no"),
    "tunnel": ("unknown", "yes", "no"),
}  # fmt: skip


def test_vocabulary_is_stable_and_round_trips():
    assert SD_VOCABULARY_VERSION == 1
    assert tuple(SD_VOCABULARY) == SD_ATTRIBUTES
    for name, labels in V1.items():
        assert SD_VOCABULARY[name][: len(labels)] == labels, name
        codes = np.arange(len(SD_VOCABULARY[name]))
        decoded = decode_attribute(name, codes)
        assert decoded[0] is None  # code 0 is unknown everywhere
        assert np.array_equal(label_codes(name, decoded), codes)
    assert all(SD_VOCABULARY["highway"].index(h) >= 2 for h in CATEGORY_OF)  # every known value has its own code
    with pytest.raises(ConfigError, match="codes must lie"):
        decode_attribute("lanes", [9])
    with pytest.raises(ConfigError, match="unknown SD attribute"):
        encode_attribute("surface", ["asphalt"])


def test_raw_values_are_normalised():
    assert encode_attribute("oneway", ["yes", "-1", "no", None, "reversible", "1", "true", "reverse"]).tolist() == [
        1, 2, 3, 0, 0, 1, 1, 2,
    ]  # fmt: skip
    assert encode_attribute("lanes", [1, 3, 12, 0, float("nan"), "2;3"]).tolist() == [1, 3, 8, 0, 0, 2]
    assert encode_attribute("layer", [-1, 0, 7, -9, None]).tolist() == [5, 6, 11, 1, 0]
    assert encode_attribute("bridge", ["yes", "viaduct", "no", None]).tolist() == [1, 1, 2, 0]
    assert encode_attribute("highway", ["residential", "footway", None]).tolist() == [8, 1, 0]


def test_oneway_follows_the_drawing_direction():
    line = np.array([[-50.0, 1.0], [0.0, 2.0], [50.0, 1.0]])
    forward_map = _map([line], ["yes"])
    reversed_map = _map([line[::-1]], ["-1"])  # the same road, digitised the other way round
    pose = np.array([[0.0, 0.0, 20.0]])
    ((a, codes_a),) = sd_patch_vectors(forward_map, pose, GRID)
    ((b, codes_b),) = sd_patch_vectors(reversed_map, pose, GRID)
    assert codes_a[:, ONEWAY].tolist() == [1] and codes_b[:, ONEWAY].tolist() == [2]  # forward, backward

    def traffic(piece, code):  # the way traffic runs: along the points (forward) or against them
        return (piece[-1] - piece[0]) * (1 if code == 1 else -1)

    assert np.allclose(traffic(a[0], 1), traffic(b[0], 2))
    flipped, flipped_codes = reverse_pieces(b, codes_b)
    assert np.allclose(flipped[0], a[0]) and np.array_equal(flipped_codes, codes_a)
    tokens = sd_tokens(b, codes_b, cap=None)  # tokens keep the drawing direction and the code
    assert np.allclose(tokens.points[0, 0], b[0][0], atol=1e-4) and tokens.attributes[0, ONEWAY] == 2


# -- tokens -----------------------------------------------------------------------------------------------


def test_long_pieces_are_split_and_resampled_evenly():
    straight = np.array([[0.0, 0.0], [100.0, 0.0]])
    bend = np.array([[0.0, 5.0], [10.0, 5.0], [10.0, 15.0]])  # 20 m, one token
    codes = np.array([[1, 8, 1, 2, 0, 0, 0], [1, 8, 3, 1, 0, 0, 0]])
    tokens = sd_tokens([straight, bend], codes, points=11, max_length_m=30.0, cap=None)
    assert tokens.points.shape == (5, 11, 2) and tokens.points.dtype == np.float32
    assert tokens.mask.all() and tokens.dropped == 0
    assert np.allclose(tokens.points[:4, :, 0], np.arange(4)[:, None] * 25 + np.linspace(0, 25, 11)[None, :])
    assert np.array_equal(tokens.attributes, codes[[0, 0, 0, 0, 1]])
    steps = np.hypot(*np.diff(tokens.points[4], axis=0).T)
    assert np.allclose(steps[[0, 1, 2, 3, 6, 7, 8, 9]], 2.0, atol=1e-5)  # 2 m apart along the arc
    assert np.allclose(tokens.points[4, 5], [10.0, 5.0])  # the corner is the middle point
    unsplit = sd_tokens([straight], codes[:1], points=3, max_length_m=None, cap=None)
    assert np.allclose(unsplit.points[0], [[0, 0], [50, 0], [100, 0]])


@settings(max_examples=50)
@given(st.lists(st.tuples(coordinate, coordinate), min_size=2, max_size=8, unique=True), st.floats(3, 80))
def test_token_points_lie_on_the_piece_in_order(points, max_length):
    piece = np.asarray(points)
    line = shapely.linestrings(piece)
    tokens = sd_tokens([piece], np.zeros((1, len(SD_ATTRIBUTES))), points=6, max_length_m=max_length, cap=None)
    assert len(tokens.points) == max(1, math.ceil(line.length / max_length - 1e-9))
    flat = tokens.points.reshape(-1, 2).astype(np.float64)
    assert shapely.distance(line, shapely.points(flat)).max() < 1e-3
    assert np.allclose(flat[0], piece[0], atol=1e-3) and np.allclose(flat[-1], piece[-1], atol=1e-3)
    assert np.allclose(tokens.points[1:, 0], tokens.points[:-1, -1], atol=1e-3)  # tokens join end to start


def test_padding_cap_and_dropped():
    pieces = [np.array([[d, -1.0], [d, 1.0]]) for d in (40.0, 5.0, 30.0, 10.0, 20.0)]
    codes = np.arange(5)[:, None] * np.ones((1, len(SD_ATTRIBUTES)), dtype=np.int64)
    capped = sd_tokens(pieces, codes, points=4, cap=3)
    assert capped.points.shape == (3, 4, 2) and capped.mask.tolist() == [True] * 3
    assert capped.dropped == 2
    assert capped.attributes[:, 0].tolist() == [1, 3, 4]  # the three nearest, in their order
    padded = sd_tokens(pieces, codes, points=4, cap=8)
    assert padded.mask.tolist() == [True] * 5 + [False] * 3 and padded.dropped == 0
    assert not padded.points[5:].any() and not padded.attributes[5:].any()
    empty = sd_tokens([], np.zeros((0, len(SD_ATTRIBUTES))), cap=4)
    assert empty.points.shape == (4, 11, 2) and not empty.mask.any()


# -- perturbation -----------------------------------------------------------------------------------------


def test_perturbed_vectors_are_the_redrawn_raster(boston_sdmap):
    poses = poses_along_lines(boston_sdmap.lines, 10, seed=11)
    noise = PoseNoise(2.0, 3.0, seed=4)
    offsets = noise.offsets(np.arange(len(poses)))
    margin = margin_needed(offsets, GRID)
    patches = sd_patch_vectors(boston_sdmap, poses, GRID, margin_m=margin)  # the true poses, grown patch
    moved = [perturb_vectors(p, c, o, GRID, margin) for (p, c), o in zip(patches, offsets)]
    redrawn = rasterize(boston_sdmap, poses, spec=SPEC, noise=noise)  # what online noise draws
    there, back = _within_one_pixel(redrawn, rasterize_vectors(moved, SPEC))
    assert there >= 0.99 and back >= 0.99, (there, back)
    unmoved = rasterize_vectors([perturb_vectors(p, c, (0, 0, 0), GRID) for p, c in patches], SPEC)
    assert min(_within_one_pixel(redrawn, unmoved)) < 0.9  # the noise did move the lines
    with pytest.warns(MarginWarning, match="margin"):
        perturb_vectors(*patches[0], (5.0, 0.0, 10.0), GRID, margin_m=1.0)


def test_perturb_points_is_the_pose_perturbation():
    rng = np.random.default_rng(0)
    pose = np.array([[120.0, -40.0, 33.0]])
    ego = rng.uniform(-30, 30, (20, 2))
    c, s = np.cos(np.radians(33.0)), np.sin(np.radians(33.0))
    city = pose[0, :2] + ego @ np.array([[c, s], [-s, c]])
    moved = PoseNoise(1.0, 1.0).apply(pose, [0])  # any pose moved in its own frame, as PoseNoise does
    offset = PoseNoise(1.0, 1.0).offsets([0])[0]
    from sdprior.raster.poses import city_to_ego

    assert np.allclose(perturb_points(ego, offset), city_to_ego(city, np.repeat(moved, 20, axis=0)))
    batch = perturb_points(np.stack([ego, ego]).astype(np.float32), np.stack([offset, np.zeros(3)]))
    assert batch.dtype == np.float32 and np.allclose(batch[1], ego, atol=1e-5)
    with pytest.raises(ConfigError, match="offset"):
        perturb_points(ego, [1.0, 2.0])


def test_perturb_points_matches_pmapnets_redraw_pose():
    pytest.importorskip("torch")
    from pmapnet.data.dataset import shift_poses  # how pmapnet eval --sd shifted moves the pose it re-draws at
    from sdprior.raster.poses import city_to_ego

    pose = np.array([[-310.0, 75.0, -121.0]])
    shift = (3.0, -2.0, 7.5)
    city = np.random.default_rng(1).uniform(-300, 300, (15, 2)) + pose[0, :2]
    ego = city_to_ego(city, np.repeat(pose, 15, axis=0))
    assert np.allclose(perturb_points(ego, shift), city_to_ego(city, np.repeat(shift_poses(pose, shift), 15, axis=0)))


# -- the cache --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sd_cache(tmp_path_factory, boston_store):
    from cli.sdprior import main

    root = tmp_path_factory.mktemp("sdcache")
    poses = poses_along_lines(load_sdmap(boston_store).lines, 10, seed=21)
    poses_file = _poses_csv(root / "poses.csv", poses)
    common = ["--sdmap", boston_store, "--poses", poses_file, "--range", "60x30", "--res", RES]
    argv = ["cache", *common, "--noise-xy", "1", "--noise-yaw", "2", "--out", root / "c", "--sd-vectors",
            "--sd-tokens-cap", "6", "--sd-token-length", "20"]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    assert main([str(a) for a in ["cache", *common, "--out", root / "plain"]]) == 0
    return root


def test_cache_sd_vectors_are_the_cached_raster(sd_cache):
    ds = CacheDataset(sd_cache / "c")
    assert ds.has_sd_vectors and ds.sd_token_settings.cap == 6
    item = ds[3]
    assert item["sd_points"].shape == (6, 11, 2) and item["sd_points"].dtype == np.float32
    assert item["sd_attributes"].shape == (6, len(SD_ATTRIBUTES)) and item["sd_attributes"].dtype == np.int64
    assert item["sd_mask"].dtype == bool and item["sd_mask"].any()
    rasters = np.stack([ds[i]["sd"] for i in range(len(ds))])
    drawn = rasterize_vectors([ds.read_sd_vectors(i) for i in range(len(ds))], ds.spec)  # at the build noise
    there, back = _within_one_pixel(rasters, drawn)
    assert there >= 0.99 and back >= 0.99, (there, back)
    tokens = [ds.read_sd_tokens(i) for i in range(len(ds))]
    assert any(t.dropped for t in tokens)  # a cap of 6 tokens of 20 m drops some on 60 m patches
    # a pose offset (online noise, a shift) moves them as a re-drawn raster
    shift = np.array([2.0, -1.0, 3.0])
    sdmap = load_sdmap(ds.store_paths["boston-seaport"])
    c, s = np.cos(np.radians(ds.poses[:, 2])), np.sin(np.radians(ds.poses[:, 2]))
    moved = ds.poses + np.column_stack((c * shift[0] - s * shift[1], s * shift[0] + c * shift[1], np.full(len(c), 3.0)))
    redrawn = rasterize(sdmap, moved, spec=ds.spec)  # as pmapnet's shift_poses re-draws it
    shifted = rasterize_vectors([ds.read_sd_vectors(i, shift) for i in range(len(ds))], ds.spec)
    there, back = _within_one_pixel(redrawn, shifted)
    assert there >= 0.99 and back >= 0.99, (there, back)


def test_cache_without_sd_vectors(sd_cache):
    ds = CacheDataset(sd_cache / "plain")
    assert not ds.has_sd_vectors and ds.sd_token_settings is None and "sd_points" not in ds[0]
    with pytest.raises(CacheError, match="--sd-vectors"):
        ds.read_sd_tokens(0)
    with pytest.raises(CacheError, match="--sd-vectors"):
        CacheDataset(sd_cache / "plain", arrays=["sd", "sd_vectors"])
    only = CacheDataset(sd_cache / "c", arrays=["sd"])
    assert "sd_points" not in only[0] and not only.has("sd_vectors")


def test_verify_finds_sd_vectors_of_other_samples(sd_cache, tmp_path, capsys):
    import shutil

    status, _, err = run_cli(capsys, "cache", "verify", sd_cache / "c", "--sd-tokens-cap", "5")
    assert_one_line_error(status, err, "--sd-tokens-cap", "rerun the build command")

    copy = tmp_path / "c"
    shutil.copytree(sd_cache / "c", copy)
    assert verify_cache(copy)["problems"] == []
    shutil.copy(sd_cache / "c" / "index.parquet", copy / "sd_vectors.parquet")  # not an SD-vector file
    assert any("sd_vectors.parquet is unreadable" in p for p in verify_cache(copy)["problems"])


# -- bad inputs -------------------------------------------------------------------------------------------


def test_a_store_without_attribute_columns_is_one_line(tmp_path, capsys):
    bare = tmp_path / "bare.parquet"
    write_sdmap_store(SDMap.from_lines([[[0, 0], [30, 0]]], city="PIT"), bare)
    status, _, err = run_cli(capsys, "rasterize", "--sdmap", bare, "--pose", "0,0,0", "--range", "60x30",
                             "--res", RES, "--out", tmp_path / "r.npy", "--vectors", tmp_path / "v.parquet")  # fmt: skip
    assert_one_line_error(status, err, "has no oneway", "sdprior extract")
    assert_no_leftovers(tmp_path, "r.npy", "v.parquet")
    poses = _poses_csv(tmp_path / "p.csv", np.array([[0.0, 0.0, 0.0]]))
    status, _, err = run_cli(capsys, "cache", "--sdmap", bare, "--poses", poses, "--range", "60x30", "--res", RES,
                             "--out", tmp_path / "c", "--sd-vectors")  # fmt: skip
    assert_one_line_error(status, err, "has no oneway")
    assert not (tmp_path / "c").exists()


def test_bad_options_are_one_line(boston_store, tmp_path, capsys):
    poses = _poses_csv(tmp_path / "p.csv", np.array([[0.0, 0.0, 0.0]]))
    common = ["cache", "--sdmap", boston_store, "--poses", poses, "--out", tmp_path / "c"]
    status, _, err = run_cli(capsys, *common, "--sd-tokens-cap", "8")
    assert_one_line_error(status, err, "--sd-tokens-cap", "--sd-vectors")
    status, _, err = run_cli(capsys, *common, "--sd-vectors", "--sd-tokens-cap", "0")
    assert_one_line_error(status, err, "--sd-tokens-cap")
    status, _, err = run_cli(capsys, *common, "--sd-vectors", "--sd-token-points", "1")
    assert_one_line_error(status, err, "--sd-token-points")
    assert not (tmp_path / "c").exists()
    status, _, err = run_cli(capsys, "rasterize", "--sdmap", boston_store, "--pose", "0,0,0",
                             "--vectors", tmp_path / "v.npy")  # fmt: skip
    assert_one_line_error(status, err, "--vectors")
    with pytest.raises(ConfigError, match="points"):
        sd_tokens([np.zeros((2, 2))], np.zeros((1, 7)), points=1)
    with pytest.raises(ConfigError, match="cap"):
        sd_tokens([np.zeros((2, 2))], np.zeros((1, 7)), cap=-1)
    with pytest.raises(ConfigError, match="attribute rows"):
        sd_tokens([np.zeros((2, 2))], np.zeros((2, 7)))
