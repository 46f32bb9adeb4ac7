"""Batch by batch rasterisation (``rasterize_batches``, ``rasterize_hdmap_batches``, the streams that
``sdprior rasterize`` / ``gt`` run) gives exactly the rasters of one call, warns once, and needs the
memory of one batch."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import AV2_LOG

from sdprior.errors import ConfigError
from sdprior.grid import PoseNoise, RasterSpec
from sdprior.hdmap import load_hdmap
from sdprior.poses.av2 import AV2Log
from sdprior.raster import FarPoseWarning, rasterize, rasterize_batches, rasterize_hdmap, rasterize_hdmap_batches
from sdprior.raster.stream import (
    PREVIEW_SAMPLES,
    batch_size_for,
    hd_sample_bytes,
    sd_sample_bytes,
    stream_hd_rasters,
    stream_sd_rasters,
    working_bytes,
)


@pytest.fixture(scope="module")
def boston_poses(nuscenes_samples) -> np.ndarray:
    return nuscenes_samples.poses[:23]


@pytest.mark.parametrize("channels", ["skeleton", "category", "direction", "distance"])
def test_sd_batches_equal_one_call(boston_sdmap, boston_poses, channels):
    spec = RasterSpec.make((60, 30), 0.3, channels=channels)
    noise = PoseNoise(1.0, 3.0, seed=5)
    indices = np.arange(100, 100 + len(boston_poses))
    whole = rasterize(boston_sdmap, boston_poses, spec=spec, noise=noise, sample_indices=indices)
    parts = list(
        rasterize_batches(boston_sdmap, boston_poses, spec=spec, noise=noise, sample_indices=indices, batch_size=5)
    )
    assert [p.stop - p.start for p, _ in parts] == [5, 5, 5, 5, 3]
    assert np.array_equal(np.concatenate([block for _, block in parts]), whole) and whole.any()


def test_hd_batches_equal_one_call():
    hdmap = load_hdmap(AV2_LOG)
    poses = AV2Log(AV2_LOG).poses[::200]
    whole = rasterize_hdmap(hdmap, poses, instances=True, directions=True)
    parts = list(rasterize_hdmap_batches(hdmap, poses, True, True, batch_size=4))
    for name in ("semantic", "instances", "directions"):
        joined = np.concatenate([getattr(raster, name) for _, raster in parts])
        assert np.array_equal(joined, getattr(whole, name)), name
    assert whole.instances.max() > 1


def test_far_poses_warn_once_for_all_batches_and_settings_fail_at_the_call(boston_sdmap, boston_poses):
    poses = np.vstack([boston_poses[:3], [[1e6, 1e6, 0], [2e6, 1e6, 0]]])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches = rasterize_batches(boston_sdmap, poses, batch_size=2)
        assert len(caught) == 1 and issubclass(caught[0].category, FarPoseWarning)  # before the first batch
        assert "2 of 5 poses" in str(caught[0].message) and "rows 3, 4" in str(caught[0].message)
        blocks = [block for _, block in batches]
    assert len(caught) == 1 and not blocks[-1].any()
    with pytest.raises(ConfigError, match="batch_size"):
        rasterize_batches(boston_sdmap, poses, batch_size=0)


def test_sd_stream_fills_the_output_by_store_groups(boston_sdmap, boston_poses):
    """Rows of several groups (here one map under two keys) land at their rows, noise by row number."""
    spec, noise = RasterSpec.make((60, 30), 0.3), PoseNoise(0.5, 0.0, seed=2)
    rows = np.arange(len(boston_poses))
    groups = {boston_sdmap: rows[1::2], boston_sdmap.path: rows[0::2]}
    out = np.zeros((len(rows), 1, *spec.grid.shape), dtype=np.uint8)
    result = stream_sd_rasters(groups, boston_poses, spec, noise, out=out, batch_size=3)
    expected = rasterize(boston_sdmap, boston_poses, spec=spec, noise=noise)
    assert np.array_equal(out, expected)
    assert np.array_equal(result.preview, expected[:PREVIEW_SAMPLES])
    assert result.lit == float(np.mean(expected > 0)) > 0


def test_hd_stream_reports_the_class_shares():
    poses = AV2Log(AV2_LOG).poses[::300]
    spec = RasterSpec.make((60, 30), 0.3)
    whole = rasterize_hdmap(AV2_LOG, poses, instances=True, spec=spec)
    semantic = np.zeros_like(whole.semantic)
    ids = np.zeros_like(whole.instances)
    result = stream_hd_rasters(AV2_LOG, poses, spec, semantic=semantic, instances=ids, batch_size=2)
    assert np.array_equal(semantic, whole.semantic) and np.array_equal(ids, whole.instances)
    assert result.class_share == tuple(float(np.mean(whole.semantic[:, c])) for c in range(3))
    assert np.array_equal(result.preview, whole.semantic[:PREVIEW_SAMPLES])


def test_memory_sizes():
    spec = RasterSpec.make((60, 30), 0.15, channels="category")
    assert sd_sample_bytes(spec) == 4 * 200 * 400
    assert sd_sample_bytes(RasterSpec.make((60, 30), 0.15, channels="distance")) > 200 * 400 * 4
    assert hd_sample_bytes(spec.grid, instances=True, directions=True) == 200 * 400 * (3 * 5 + 37)
    assert batch_size_for(10) == 256 and batch_size_for(10**9) == 1 and batch_size_for(2**20) == 256
    assert batch_size_for(4 * 2**20) == 64
    assert working_bytes(3, 1000) == (3 + 3) * 1000 and working_bytes(1000, 1000, picture=True) == (256 + 32) * 1000
