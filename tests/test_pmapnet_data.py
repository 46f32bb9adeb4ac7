"""pmapnet.data: tensors from sdprior caches, online SD misalignment, the cached-BEV file layout.

The tiny caches (``caches``) are conftest's :func:`conftest.tiny_caches`.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pmapnet.data import MapDataset, SDInput, check_compatible, open_cache, shift_poses  # noqa: E402
from pmapnet.errors import DataError  # noqa: E402


def test_items_are_model_tensors(caches):
    ds = MapDataset(caches.train)
    item = ds[3]
    assert set(item) == {"sd", "gt", "instances", "directions", "index"}
    assert item["sd"].dtype == torch.float32 and item["sd"].shape == (1, 40, 80)
    assert item["gt"].dtype == torch.float32 and item["gt"].shape == (3, 40, 80)
    assert item["instances"].dtype == torch.int64 and item["directions"].shape == (37, 40, 80)
    assert item["index"].dtype == torch.int64 and int(item["index"]) == 3
    raw = ds.cache[3]
    assert np.array_equal(item["gt"].numpy(), raw["gt"].astype(np.float32))
    assert np.array_equal(item["sd"].numpy(), raw["sd"].astype(np.float32))
    assert item["gt"].sum() > 0 and item["sd"].sum() > 0  # the fixture patches have map content
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["index"].tolist() == [0, 1] and batch["sd"].shape == (2, 1, 40, 80)
    assert ds[(5, 3)]["sd"].equal(item["sd"])  # cached SD: the epoch does not matter


def test_redrawing_at_zero_noise_reproduces_the_cache(caches):
    """The online path draws with the cache's own spec: zero noise gives the cached rasters exactly."""
    ds = MapDataset(caches.train, SDInput("shifted", shift=(0.0, 0.0, 0.0)))
    assert ds.sd.redraws
    for i in range(len(ds)):
        assert np.array_equal(ds[i]["sd"].numpy(), ds.cache[i]["sd"].astype(np.float32)), i


def test_online_noise_is_fresh_each_epoch_and_reproducible(caches):
    ds = MapDataset(caches.train, SDInput("noise", xy_m=2.0, yaw_deg=3.0, seed=7))
    cached = ds.cache[2]["sd"].astype(np.float32)
    e0, e0_again, e1 = ds[(0, 2)]["sd"], ds[(0, 2)]["sd"], ds[(1, 2)]["sd"]
    assert e0.equal(e0_again)
    assert not e0.equal(e1)
    assert not np.array_equal(e0.numpy(), cached)
    # the noise of (seed + epoch, index) is sdprior's PoseNoise: the same as rasterize with that noise
    from sdprior.grid import PoseNoise
    from sdprior.raster.sd import rasterize

    expected = rasterize(
        caches.store, ds.cache.poses[2:3], spec=ds.spec, noise=PoseNoise(2.0, 3.0, 7 + 1), sample_indices=[2]
    )[0]
    assert np.array_equal(e1.numpy(), expected.astype(np.float32))
    # another dataset object (e.g. in a worker or another rank) draws the same
    other = MapDataset(caches.train, SDInput("noise", xy_m=2.0, yaw_deg=3.0, seed=7))
    assert other[(1, 2)]["sd"].equal(e1)


def test_shift_and_none(caches):
    shifted = MapDataset(caches.train, SDInput("shifted", shift=(0.0, 3.0, 0.0)))
    none = MapDataset(caches.train, SDInput("none"))
    base = MapDataset(caches.train)
    assert none[1]["sd"].sum() == 0 and none[1]["gt"].equal(base[1]["gt"])
    assert not shifted[1]["sd"].equal(base[1]["sd"])
    # a pose moved 3 m to the left sees the map 3 m (10 px) to its right: rows shift down by 10
    moved, plain = shifted[1]["sd"][0].numpy(), base[1]["sd"][0].numpy()
    assert np.abs(moved[10:-10] - plain[20:]).mean() < np.abs(moved[10:-10] - plain[10:-10]).mean()


def test_shift_poses_is_ego_frame():
    poses = np.array([[10.0, 20.0, 90.0]])  # facing north
    out = shift_poses(poses, (2.0, 1.0, 5.0))  # 2 m forward (north), 1 m left (west)
    assert np.allclose(out, [[9.0, 22.0, 95.0]])


def test_cached_bev_layout(caches, tmp_path):
    ds = MapDataset(caches.val)
    bev = tmp_path / "bev"
    bev.mkdir()
    rng = np.random.default_rng(0)
    for k, sid in enumerate(ds.cache.sample_ids):
        np.save(bev / f"{sid}.npy", rng.normal(size=(6, 40, 80)).astype(np.float16 if k % 2 else np.float32))
    with_bev = MapDataset(caches.val, bev_dir=bev, bev_channels=6)
    item = with_bev[1]
    assert item["bev"].dtype == torch.float32 and item["bev"].shape == (6, 40, 80)
    expected = np.load(bev / f"{ds.cache.sample_ids[1]}.npy").astype(np.float32)
    assert np.array_equal(item["bev"].numpy(), expected)
    with pytest.raises(DataError, match="the model expects 3"):
        MapDataset(caches.val, bev_dir=bev, bev_channels=3)
    os.remove(bev / f"{ds.cache.sample_ids[4]}.npy")
    with pytest.raises(DataError, match=f"no cached BEV features for sample '{ds.cache.sample_ids[4]}'"):
        MapDataset(caches.val, bev_dir=bev, bev_channels=6)
    np.save(bev / f"{ds.cache.sample_ids[4]}.npy", np.zeros((6, 40, 81), np.float32))
    with pytest.raises(DataError, match=r"must be \(C, 40, 80\)"):
        MapDataset(caches.val, bev_dir=bev)[4]
    with pytest.raises(DataError, match="not a directory"):
        MapDataset(caches.val, bev_dir=tmp_path / "nowhere")


def test_refusals(caches, tmp_path):
    with pytest.raises(DataError, match="no ground truth"):
        open_cache(caches.nogt, "training")
    assert len(open_cache(caches.nogt, "prediction", require_gt=False)) == 8
    with pytest.raises(DataError, match="cache not found"):
        open_cache(tmp_path / "missing", "training")
    train = open_cache(caches.train, "training")
    with pytest.raises(DataError, match="differ in grid"):
        check_compatible(train, open_cache(caches.grid2, "validation"))
    with pytest.raises(DataError, match="differ in SD channels: 1 .* vs 4"):
        check_compatible(train, open_cache(caches.cat4, "validation"))
    with pytest.raises(DataError, match="unknown SD input mode"):
        SDInput("blur")
