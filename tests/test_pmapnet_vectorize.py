"""pmapnet's post-processing (heads -> vector elements), ``pmapnet predict --vectors`` and ``pmapnet eval
--vectors``: hand-made heads with known answers, oracle heads from a real nuScenes fixture cache scored
with MapTR's protocol, and the commands' files and JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import BOSTON_MAP, NUSCENES_ROOT, _sdprior, run_pmapnet, tiny

from pmapnet.config.vectorize import VectorizeConfig
from pmapnet.errors import ConfigError
from pmapnet.vectorize import vectorize_heads
from pmapnet.vectorize.instances import dbscan, pool_pixels, standard_scale
from pmapnet.vectorize.oracle import oracle_heads
from sdprior.grid import EgoGrid

pytestmark = pytest.mark.usefixtures("one_thread")

#: 20 x 10 m at 0.1 m: 100 x 200 px
GRID = EgoGrid.make((20.0, 10.0), 0.1)
N_DIR = 36


def heads_of(lines: list[tuple[int, int, np.ndarray]], grid: EgoGrid = GRID, seed: int = 0):
    """Oracle-style heads of ``lines`` = (class index, instance key, (K, 2) ego points): 5 px thick lines,
    one seeded embedding centre per key, the direction planes of each segment's heading (both senses)."""
    import cv2

    h, w = grid.shape
    gt = np.zeros((3, h, w), np.uint8)
    inst = np.zeros((3, h, w), np.int32)
    dirs = np.zeros((N_DIR + 1, h, w), np.uint8)
    for cls, key, pts in lines:
        px = np.round(grid.ego_to_pixel(pts)).astype(np.int32)
        cv2.polylines(gt[cls], [px], False, 1, 5)
        cv2.polylines(inst[cls], [px], False, int(key), 5)
        for a, b in zip(px[:-1], px[1:]):
            heading = np.degrees(np.arctan2(b[1] - a[1], b[0] - a[0])) % 360
            for k in (int(round(heading / 10)) % N_DIR, int(round((heading + 180) / 10)) % N_DIR):
                plane = np.zeros((h, w), np.uint8)
                cv2.line(plane, tuple(int(v) for v in a), tuple(int(v) for v in b), 1, 5)
                dirs[k + 1] |= plane
    dirs[0] = (gt.max(axis=0) == 0).astype(np.uint8)
    return oracle_heads(gt, inst, dirs, spread=0.1, seed=seed)


def line(x0: float, y0: float, x1: float, y1: float, n: int = 20) -> np.ndarray:
    return np.column_stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)])


def test_two_parallel_lines_with_distinct_embeddings_are_two_straight_elements():
    heads = heads_of([(0, 1, line(-9, -1.5, 9, -1.5)), (0, 2, line(-9, 1.5, 9, 1.5))])
    elements = vectorize_heads(*heads, GRID)
    assert [e.cls for e in elements] == ["divider", "divider"]
    ys = sorted(float(np.median(e.points[:, 1])) for e in elements)
    assert ys == pytest.approx([-1.5, 1.5], abs=0.1)
    for e in elements:
        assert np.abs(e.points[:, 1] - e.points[0, 1]).max() < 0.15  # straight
        assert e.points[:, 0].min() < -8.5 and e.points[:, 0].max() > 8.5  # whole length
        assert e.points[0, 0] < e.points[-1, 0]  # starts at its rear-most end


def test_same_embedding_touching_lines_stay_one_instance_and_a_side_branch_is_its_own_polyline():
    # a T: one instance, a 9 m main line and a 4 m branch -> two polylines, the branch joined to the line
    heads = heads_of([(2, 1, line(-9, 0, 9, 0)), (2, 1, line(0, 0, 0, 4))])
    elements = vectorize_heads(*heads, GRID)
    assert len(elements) == 2 and {e.cls for e in elements} == {"boundary"}
    lengths = sorted(float(np.hypot(*np.diff(e.points, axis=0).T).sum()) for e in elements)
    assert lengths[0] == pytest.approx(4.0, abs=0.5) and lengths[1] == pytest.approx(18.0, abs=0.5)


def test_an_instance_in_pieces_far_apart_keeps_every_piece_and_a_small_gap_is_joined():
    far = heads_of([(0, 1, line(-9, 0, -2.5, 0)), (0, 1, line(2.5, 0, 9, 0))])  # 5 m gap > join_px (3 m)
    pieces = vectorize_heads(*far, GRID)
    assert len(pieces) == 2
    assert sorted(round(float(e.points[:, 0].mean())) for e in pieces) == [-6, 6]
    near = heads_of([(0, 1, line(-9, 0, -1, 0)), (0, 1, line(1, 0, 9, 0))])  # 2 m gap inside the patch
    joined = vectorize_heads(*near, GRID)
    assert len(joined) == 1 and joined[0].points[:, 0].min() < -8.5 and joined[0].points[:, 0].max() > 8.5
    apart = vectorize_heads(*near, GRID, VectorizeConfig(join_px=0))
    assert len(apart) == 2


def _nearest(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """For each target point, the distance to the nearest of ``points``."""
    return np.min(np.linalg.norm(points[None] - targets[:, None], axis=2), axis=1)


def test_a_crossing_whose_short_sides_lie_under_the_curbs_is_one_ring_on_the_curbs():
    # the arg-max hides the crossing's short sides under the two boundaries (boundary > ped_crossing)
    corners = np.array([(-2.0, -3.0), (2.0, -3.0), (2.0, 3.0), (-2.0, 3.0)])
    ring = np.vstack([corners, corners[:1]])
    curbs = [(2, 2, line(-9, 3, 9, 3)), (2, 3, line(-9, -3, 9, -3))]
    heads = heads_of([(1, 1, ring), *curbs])
    crossings = [e for e in vectorize_heads(*heads, GRID) if e.cls == "ped_crossing"]
    assert len(crossings) == 1
    points = crossings[0].points
    assert np.array_equal(points[0], points[-1])  # closed
    assert _nearest(points, corners).max() < 0.15  # its corners on the curbs' centre lines, not inside them
    assert _nearest(corners, points[:-1]).max() < 0.15
    # not bridged across the curbs: two open sides, still reaching the curbs' centre lines
    sides = [e for e in vectorize_heads(*heads, GRID, VectorizeConfig(cover_join_px=0)) if e.cls == "ped_crossing"]
    assert len(sides) == 2
    for e in sides:
        assert sorted(np.round(e.points[[0, -1], 1], 1).tolist()) == pytest.approx([-3.0, 3.0], abs=0.15)


def test_a_divider_hidden_under_another_class_is_bridged_where_the_gap_is_covered():
    # two touching boundaries hide 10 px of the divider (more than the trace's 7 px bridges)
    curbs = [(2, 2, line(-0.25, -4, -0.25, 4)), (2, 3, line(0.25, -4, 0.25, 4))]
    heads = heads_of([(0, 1, line(-9, 0, 9, 0)), *curbs])
    cfg = VectorizeConfig(join_px=2)  # too short for a plain join: only the cover rule bridges it
    dividers = [e for e in vectorize_heads(*heads, GRID, cfg) if e.cls == "divider"]
    assert len(dividers) == 1
    assert dividers[0].points[[0, -1], 0] == pytest.approx([-9.0, 9.0], abs=0.15)
    assert np.abs(dividers[0].points[:, 1]).max() < 0.1
    # never joined: two pieces, each hidden end carried to the middle of the cover (x = 0), not left at
    # its near edge (so that with a join they meet)
    apart = [e for e in vectorize_heads(*heads, GRID, VectorizeConfig(join_px=0)) if e.cls == "divider"]
    assert len(apart) == 2
    assert sorted(abs(float(e.points[k, 0])) for e in apart for k in (0, -1))[:2] == pytest.approx([0, 0], abs=0.2)


def test_an_instance_smaller_than_min_samples_is_kept_and_its_neighbour_ends_straight():
    # a 0.5 m divider continuing a 14 m one (another map polyline): ~45 px, under DBSCAN's min_samples (50)
    heads = heads_of([(0, 1, line(-9, 0, 5, 0)), (0, 2, line(5, 0, 5.5, 0))])
    elements = sorted(vectorize_heads(*heads, GRID), key=lambda e: float(e.points[0, 0]))
    assert [e.cls for e in elements] == ["divider", "divider"]
    long, short = elements
    assert long.points[[0, -1], 0] == pytest.approx([-9.0, 5.0], abs=0.1)  # its ends: the line's own ends
    assert np.abs(long.points[:, 1]).max() < 0.1  # not bent into a thinning fork at the junction
    assert short.points[[0, -1], 0] == pytest.approx([5.0, 5.5], abs=0.1)


def test_a_line_along_the_patch_edge_is_joined_across_a_gap_not_taken_for_a_cut():
    crossing = np.array([(-1.0, 3.0), (-1.0, 6.0), (1.0, 6.0), (1.0, 3.0), (-1.0, 3.0)])  # cut by the edge
    heads = heads_of([(0, 1, line(-9, 4.85, 9, 4.85)), (1, 2, crossing)])
    dividers = [e for e in vectorize_heads(*heads, GRID) if e.cls == "divider"]
    assert len(dividers) == 1
    assert dividers[0].points[[0, -1], 0] == pytest.approx([-9.0, 9.0], abs=0.15)


def test_the_inner_rim_of_a_line_just_outside_the_patch_is_no_element():
    # a boundary 0.1 m outside the left edge (y = 5 m) shows as a 1-2 px band: the GT, cut to the patch,
    # has nothing there; one 0.3 m inside is kept
    outside = vectorize_heads(*heads_of([(2, 1, line(-9, 5.1, 9, 5.1))]), GRID)
    assert outside == []
    inside = vectorize_heads(*heads_of([(2, 1, line(-9, 4.7, 9, 4.7))]), GRID)
    assert len(inside) == 1 and inside[0].points[:, 1] == pytest.approx(4.7, abs=0.1)


def test_the_fast_arg_max_and_instance_parting_equal_their_definitions():
    from pmapnet.vectorize.centreline import part_instances
    from pmapnet.vectorize.instances import arg_max

    rng = np.random.default_rng(4)
    scores = rng.normal(size=(4, 30, 40)).astype(np.float32)
    scores[1:3, :5] = 7.0  # ties: the first channel wins
    assert np.array_equal(arg_max(scores), scores.argmax(axis=0))
    ids = rng.integers(0, 6, (30, 40)).astype(np.int32)
    padded = np.pad(ids, 1)
    expected = ids > 0
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            nb = padded[1 + dr : 31 + dr, 1 + dc : 41 + dc]
            expected &= ~((nb > 0) & (nb < ids))
    assert np.array_equal(part_instances(ids), expected)


def test_more_than_255_instances_are_all_found():
    grid = EgoGrid.make((60.0, 30.0), 0.15)  # 200 x 400 px
    lines = []
    key = 0
    for col in range(50):
        for row in range(6):
            key += 1
            x = -29.0 + col * 1.18
            y = -13.5 + row * 4.8
            lines.append((1, key, line(x, y, x, y + 3.2, 4)))
    heads = heads_of(lines, grid)
    cfg = VectorizeConfig(min_area_px=20, dbscan_min_samples=20)
    elements = vectorize_heads(*heads, grid, cfg)
    assert len(elements) == 300 > 255
    assert {e.cls for e in elements} == {"ped_crossing"}


def test_empty_heads_give_no_element_and_random_heads_give_valid_ones():
    h, w = GRID.shape
    seg = np.zeros((4, h, w), np.float32)
    seg[0] = 5.0
    assert vectorize_heads(seg, np.zeros((16, h, w), np.float32), np.zeros((37, h, w), np.float32), GRID) == []
    rng = np.random.default_rng(3)
    noise = [
        rng.normal(0, s, shape).astype(np.float32) for s, shape in ((2, (4, h, w)), (1, (16, h, w)), (1, (37, h, w)))
    ]
    cfg = VectorizeConfig(min_area_px=10, dbscan_min_samples=5, dbscan_pool_px=1, dbscan_max_points=0)
    for e in vectorize_heads(*noise, GRID, cfg):
        assert 0.0 <= e.score <= 1.0
        assert e.points.shape[0] >= 2 and np.isfinite(e.points).all()
        assert np.abs(e.points[:, 0]).max() <= 10 and np.abs(e.points[:, 1]).max() <= 5


def test_an_unlearnt_embedding_is_clustered_through_a_capped_subset_with_a_warning():
    from pmapnet.vectorize.instances import VectorizeWarning

    h, w = GRID.shape
    rng = np.random.default_rng(5)
    seg = np.zeros((4, h, w), np.float32)
    seg[1, 20:80, 20:180] = 5.0  # one large divider blob
    embedding = rng.normal(0, 1, (16, h, w)).astype(np.float32)  # per-pixel noise: nothing to pool
    direction = np.zeros((37, h, w), np.float32)
    cfg = VectorizeConfig(dbscan_max_points=500, dbscan_min_samples=5)
    with pytest.warns(VectorizeWarning, match="dbscan_max_points = 500"):
        elements = vectorize_heads(seg, embedding, direction, GRID, cfg)
    assert all(e.cls == "divider" and 0 <= e.score <= 1 for e in elements)


def test_dbscan_is_scikit_learns_and_pooling_keeps_the_labels():
    sklearn_cluster = pytest.importorskip("sklearn.cluster")
    rng = np.random.default_rng(0)
    centres = rng.normal(0, 4, (6, 16))
    points = np.concatenate([c + rng.normal(0, 0.3, (80, 16)) for c in centres] + [rng.normal(0, 6, (40, 16))])
    weight = rng.integers(1, 4, len(points)).astype(np.float64)
    for eps, min_samples in ((1.5, 50), (2.0, 20), (1.0, 5)):
        ours = dbscan(points, weight, eps, min_samples)
        theirs = sklearn_cluster.DBSCAN(eps=eps, min_samples=min_samples).fit_predict(points, sample_weight=weight)
        assert np.array_equal(ours, theirs)
    # pooled pixels: a tile's members agree within the tolerance, labels equal the per-pixel ones
    rows, cols = np.divmod(np.arange(len(points)), 40)
    scaled = standard_scale(points)
    pooled, w, point = pool_pixels(rows, cols, scaled, 4, 0.75)
    assert len(pooled) < len(points) and w.sum() == len(points)
    assert np.all(np.linalg.norm(scaled - pooled[point], axis=1) <= 1.5 + 1e-9)
    per_pixel = dbscan(scaled, np.ones(len(points)), 1.5, 50)
    assert np.array_equal(dbscan(pooled, w.astype(float), 1.5, 50)[point], per_pixel)


def test_config_is_validated_with_its_key():
    with pytest.raises(ConfigError) as info:
        VectorizeConfig(dbscan_eps=0)
    assert info.value.key == "vectorize.dbscan_eps"
    with pytest.raises(ConfigError, match="vectorize.ridge"):
        VectorizeConfig(ridge="random")
    assert VectorizeConfig.from_dict(VectorizeConfig().to_dict()) == VectorizeConfig()
    nms = vectorize_heads(*heads_of([(0, 1, line(-9, 0, 9, 0))]), GRID, VectorizeConfig(ridge="nms"))
    assert len(nms) == 1


# -- the oracle heads of a real nuScenes cache, scored under MapTR's protocol ------------------------------


@pytest.fixture(scope="module")
def nuscenes_cache(tmp_path_factory):
    """The nuScenes fixture at P-MapNet's 60 x 30 m setting (0.15 m: 200 x 400 px), instances, directions."""
    out = tmp_path_factory.mktemp("vectorize") / "nuscenes60"
    _sdprior("cache", "--city", "boston-seaport", "--dataroot", NUSCENES_ROOT, "--hdmap", "auto", "--instances",
             "--directions", "--range", "60x30", "--res", "0.15", "--out", out)  # fmt: skip
    return out


def test_oracle_heads_of_the_gt_rasters_vectorise_close_to_the_gt_vectors(nuscenes_cache):
    from pmapnet.vectors import cache_gt_vectors
    from sdprior.cache import CacheDataset
    from sdprior.metrics.vector_eval import evaluate_vectors
    from sdprior.vectors import vectors_frame

    ds = CacheDataset(nuscenes_cache)
    assert set(ds.hd_sources) == {str(BOSTON_MAP.resolve())}
    grid = ds.config.spec.grid
    picked = list(range(0, len(ds), 10))
    pred = {}
    for i in picked:
        s = ds[i]
        heads = oracle_heads(s["gt"], s["instances"], s["directions"], spread=0.125, seed=i)
        pred[ds.sample_ids[i]] = [(e.cls, e.points, e.score) for e in vectorize_heads(*heads, grid)]
    gt = cache_gt_vectors(ds, grid)
    gt = gt[gt["sample_id"].isin(pred)]
    gt.attrs = {k: dict(v, sample_ids=list(pred)) if isinstance(v, dict) and "sample_ids" in v else v
                for k, v in gt.attrs.items()}  # fmt: skip
    frame = vectors_frame(pred, role="pred")
    result = evaluate_vectors(frame, gt, protocol="maptr", range_m=(60.0, 30.0))
    assert result["map"] >= 0.9
    assert min(result["ap"][c]["1.5"] for c in result["ap"]) >= 0.9


# -- the commands ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vector_run(caches, tmp_path_factory):
    """A tiny run trained 2 steps through the CLI."""
    from pmapnet.cli import main
    from pmapnet.config import to_toml

    root = tmp_path_factory.mktemp("pmapnet-vectors")
    config = root / "tiny.toml"
    config.write_text(to_toml(tiny(**{"optim.lr": 4e-3})))
    out = root / "run"
    status = main(
        ["train", "--train-cache", caches.train, "--val-cache", caches.val, "--config", config]
        + ["--max-steps", "2", "--out", out, "--quiet", "--seed", "1"]
    )
    assert status == 0
    return out


#: post-processing that finds elements in a 2-step model's noisy 40 x 80 px heads
LOOSE = ["--set", "vectorize.min_area_px=5", "--set", "vectorize.dbscan_min_samples=5", "--set", "vectorize.close_px=0"]


def test_predict_vectors_writes_a_geoparquet_in_the_city_crs(vector_run, caches, tmp_path, capsys):
    import geopandas as gpd

    out = tmp_path / "pred"
    status, stdout, err = run_pmapnet(
        capsys, "predict", "--run", vector_run, "--cache", caches.val, "--out", out, "--vectors", "--png",
        "--png-limit", "1", "--device", "cpu", *LOOSE,
    )  # fmt: skip
    assert status == 0, err
    assert "vectors.parquet" in stdout
    frame = gpd.read_parquet(out / "vectors.parquet")
    assert {"sample_id", "class", "score", "geometry", "geometry_city"} <= set(frame.columns)
    assert frame.geometry_city.crs is not None and frame.geometry.crs is None
    assert set(frame["class"]) <= {"divider", "ped_crossing", "boundary"}
    assert frame["score"].between(0, 1).all()
    info = json.loads((out / "predict.json").read_text())
    assert info["vectors"]["file"] == "vectors.parquet" and info["vectors"]["samples"] == 8
    assert info["vectors"]["vectorize"]["min_area_px"] == 5
    assert len(list((out / "png").glob("*.png"))) == 1


def test_eval_vectors_adds_the_vector_ap_to_the_json(vector_run, caches, capsys):
    argv = ["eval", "--run", vector_run, "--cache", caches.val, "--device", "cpu", "--fps-runs", "0", "--no-ap"]
    status, stdout, err = run_pmapnet(capsys, *argv, "--vectors", "--protocol", "pmapnet", "--json", *LOOSE)
    assert status == 0, err
    result = json.loads(stdout)
    vector = result["vector"]
    assert vector["protocol"] == "pmapnet"
    assert set(vector["ap"]) == {"divider", "ped_crossing", "boundary"}
    assert all(set(v) == {"0.5", "1.0", "1.5"} for v in vector["ap"].values())
    assert "map" in vector and vector["samples"] == 8
    assert vector["postprocess"]["samples"] == 8 and "miou" in result  # beside the raster metrics
    status, stdout, err = run_pmapnet(capsys, *argv, "--vectors")
    assert status == 0, err
    assert "vector mAP" in stdout


def test_vector_flags_refuse_bad_input_in_one_line(vector_run, caches, capsys):
    argv = ["eval", "--run", vector_run, "--cache", caches.val, "--device", "cpu", "--fps-runs", "0", "--no-ap"]
    status, _, err = run_pmapnet(capsys, *argv, "--vectors", "--set", "vectorize.bogus=1")
    assert status == 2 and err.count("\n") == 1 and "vectorize.bogus" in err
    status, _, err = run_pmapnet(capsys, *argv, "--vectors", "--set", "optim.lr=1")
    assert status == 2 and err.count("\n") == 1 and "vectorize.KEY" in err
    status, _, err = run_pmapnet(capsys, *argv, "--set", "vectorize.dbscan_eps=1")
    assert status == 2 and err.count("\n") == 1 and "--vectors" in err
