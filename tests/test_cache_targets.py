"""HD targets of a cache next to ``gt``: instance ids (uint16) and bit-packed direction masks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import BOSTON_MAP, NUSCENES_ROOT, assert_one_line_error, run_cli
from hypothesis import given
from hypothesis import strategies as st

from sdprior.cache import CacheConfig, CacheDataset, build_cache, verify_cache
from sdprior.cache.build import MAX_INSTANCES, instance_ids_uint16
from sdprior.errors import CacheError

CONFIG = CacheConfig.make(range_m=(60, 30), resolution=0.3, chunk_size=16, instances=True, directions=True)


@pytest.fixture(scope="module")
def cache(tmp_path_factory, nuscenes_samples, boston_store):
    out = tmp_path_factory.mktemp("targets") / "cache"
    build_cache(
        out,
        nuscenes_samples,
        {"boston-seaport": boston_store},
        CONFIG,
        [BOSTON_MAP] * len(nuscenes_samples),
        progress=False,
    )
    return out


@pytest.fixture(scope="module")
def expected(nuscenes_samples):
    from sdprior.hdmap import load_hdmap
    from sdprior.raster.hd import rasterize_hdmap

    return rasterize_hdmap(
        load_hdmap(BOSTON_MAP), nuscenes_samples.poses, instances=True, directions=True, spec=CONFIG.spec
    )


def stacked(ds, name):
    return np.stack([ds[i][name] for i in range(len(ds))])


def test_targets_equal_rasterize_hdmap(cache, expected):
    ds = CacheDataset(cache)
    assert ds.arrays == ["sd", "gt", "instances", "directions"]
    gt, instances, directions = (stacked(ds, n) for n in ("gt", "instances", "directions"))
    assert np.array_equal(gt, expected.semantic) and gt.any()
    assert instances.dtype == np.uint16 and instances.shape == (len(ds), 3, 100, 200)
    assert np.array_equal(instances, expected.instances) and instances.max() > 1
    assert directions.dtype == np.uint8 and directions.shape == (len(ds), 37, 100, 200)
    assert np.array_equal(directions, expected.directions)
    assert set(np.unique(directions)) == {0, 1} and directions[:, 1:].any()
    assert np.array_equal(directions[:, 0], gt.max(axis=1) == 0)  # channel 0 is the background


def test_directions_are_bit_packed_on_disk(cache, expected):
    manifest = json.loads((cache / "manifest.json").read_text())
    assert manifest["arrays"]["directions"] == {
        "dtype": "uint8",
        "shape": [37, 100, 200],
        "encoding": "packbits",
        "stored_dtype": "uint8",
        "stored_shape": [5, 100, 200],
    }
    assert manifest["arrays"]["instances"]["dtype"] == "uint16"
    assert manifest["arrays"]["instances"]["encoding"] == "raw"
    assert manifest["config"]["instances"] is True and manifest["config"]["directions"] is True
    stored = np.load(cache / "chunks" / "directions-00000.npy")
    assert stored.shape == (16, 5, 100, 200) and stored.dtype == np.uint8
    assert np.array_equal(np.unpackbits(stored, axis=1, count=37), expected.directions[:16])
    assert np.array_equal(stored, np.packbits(expected.directions[:16], axis=1))
    sizes = {name: (cache / "chunks" / f"{name}-00000.npy").stat().st_size for name in ("gt", "directions")}
    assert sizes["directions"] < 2 * sizes["gt"]  # 5 bytes a pixel, not 37
    assert verify_cache(cache, progress=False)["ok"] == 5


def test_views_and_copies_of_the_targets(cache):
    views, copies = CacheDataset(cache, copy=False)[20], CacheDataset(cache)[20]
    for name in ("sd", "gt", "instances", "directions"):
        assert type(views[name]) is np.ndarray and type(copies[name]) is np.ndarray, name
        assert np.array_equal(views[name], copies[name]) and copies[name].flags.writeable
    assert not views["instances"].flags.writeable
    assert views["directions"].flags.writeable  # unpacked on read: always a new array


def test_instance_ids_beyond_uint16_are_refused():
    ids = np.zeros((2, 3, 4, 4), dtype=np.int32)
    ids[1, 2, 0, 0] = MAX_INSTANCES
    assert instance_ids_uint16(ids, ["a", "b"]).dtype == np.uint16
    assert instance_ids_uint16(ids, ["a", "b"])[1, 2, 0, 0] == 65535
    ids[1, 2, 3, 3] = MAX_INSTANCES + 1
    with pytest.raises(CacheError, match=r"sample 'b' has 65,536 boundary instances .*uint16 \(at most 65,535"):
        instance_ids_uint16(ids, ["a", "b"])


def test_cli_builds_the_targets_and_needs_an_hdmap(tmp_path, boston_store, capsys):
    base = ["cache", "--sdmap", boston_store, "--dataroot", NUSCENES_ROOT, "--range", "60x30"]
    status, _, err = run_cli(capsys, *base, "--directions", "--out", tmp_path / "none")
    assert_one_line_error(status, err, "instance and direction targets", "HD map")
    assert not (tmp_path / "none").exists()
    status, _, _ = run_cli(capsys, *base, "--hdmap", "auto", "--instances", "--out", tmp_path / "c")
    ds = CacheDataset(tmp_path / "c")
    assert status == 0 and ds.arrays == ["sd", "gt", "instances"] and ds.has("instances") and not ds.has("directions")
    assert ds.config.instances and not ds.config.directions


@given(
    planes=st.integers(1, 40),
    height=st.integers(1, 9),
    width=st.integers(1, 17),
    density=st.floats(0, 1),
    seed=st.integers(0, 2**16),
)
def test_plane_packing_is_numpys_packbits(planes, height, width, density, seed):
    """The fast (8 pixels a word) and fallback paths both equal np.packbits / np.unpackbits on the class axis."""
    from sdprior.cache.layout import pack_planes, unpack_planes

    rng = np.random.default_rng(seed)
    values = (rng.random((2, planes, height, width)) < density).astype(np.uint8)
    packed = pack_planes(values)
    assert packed.dtype == np.uint8 and np.array_equal(packed, np.packbits(values, axis=1))
    for i in range(2):
        unpacked = unpack_planes(packed[i], planes)
        assert type(unpacked) is np.ndarray and unpacked.dtype == np.uint8
        assert np.array_equal(unpacked, np.unpackbits(packed[i], axis=0, count=planes))
        assert np.array_equal(unpacked, values[i])
