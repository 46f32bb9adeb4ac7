"""`CacheDataset`: items, transforms, plain arrays, integer indices, accessors, old formats, light import."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest
from conftest import BOSTON_MAP, REPO, assert_one_line_error, one_line_message, run_cli

from sdprior.cache import CacheConfig, CacheDataset, build_cache, read_manifest
from sdprior.errors import CacheError
from sdprior.grid import EgoGrid, PoseNoise, RasterSpec

CONFIG = CacheConfig.make(range_m=(60, 30), resolution=0.15, chunk_size=16, noise_xy_m=0.5, seed=4, directions=True)


@pytest.fixture(scope="module")
def cache(tmp_path_factory, nuscenes_samples, boston_store):
    out = tmp_path_factory.mktemp("dataset") / "cache"
    build_cache(
        out,
        nuscenes_samples,
        {"boston-seaport": boston_store},
        CONFIG,
        [BOSTON_MAP] * len(nuscenes_samples),
        progress=False,
    )
    return out


def test_items(cache, nuscenes_samples):
    ds = CacheDataset(cache)
    item = ds[33]
    assert set(item) == {"sd", "gt", "directions", "pose", "index", "sample_id", "city"}
    assert item["sd"].shape == (1, 200, 400) and item["sd"].dtype == np.uint8
    assert item["gt"].shape == (3, 200, 400) and item["gt"].dtype == np.uint8
    assert item["directions"].shape == (37, 200, 400) and item["directions"].dtype == np.uint8
    assert item["pose"].dtype == np.float64 and np.array_equal(item["pose"], nuscenes_samples.poses[33])
    assert item["index"] == 33 and type(item["index"]) is int
    assert item["sample_id"] == nuscenes_samples.sample_ids[33] and item["city"] == "boston-seaport"
    assert len(ds) == len(nuscenes_samples) == 70 and np.array_equal(ds.poses, nuscenes_samples.poses)
    assert ds.sample_ids == nuscenes_samples.sample_ids and ds.cities == ["boston-seaport"] * 70


def test_accessors(cache, boston_store):
    ds = CacheDataset(cache, arrays=["gt"])
    assert ds.spec == RasterSpec.make((60, 30), 0.15) == CONFIG.spec and isinstance(ds.spec, RasterSpec)
    assert ds.grid == EgoGrid(60, 30, 0.15) and ds.grid.shape == (200, 400)
    assert ds.noise == PoseNoise(0.5, 0.0, 4)
    assert ds.config == CONFIG
    assert ds.store_paths == {"boston-seaport": boston_store.resolve()}
    assert ds.available == ("sd", "gt", "directions") and ds.arrays == ["gt"]
    assert ds.has("gt") and not ds.has("sd") and not ds.has("instances")
    assert ds.array_info("directions").shape == (37, 200, 400) and ds.array_info("directions").encoding == "packbits"
    with pytest.raises(CacheError, match="no array instances"):
        ds.array_info("instances")
    assert repr(ds).startswith("CacheDataset(") and "70 samples" in repr(ds)


def test_copies_are_plain_writable_ndarrays_and_views_are_read_only(cache):
    copy, view = CacheDataset(cache)[5], CacheDataset(cache, copy=False)[5]
    for name in ("sd", "gt", "directions", "pose"):
        assert type(copy[name]) is np.ndarray and copy[name].flags.writeable, name
        assert type(view[name]) is np.ndarray and np.array_equal(copy[name], view[name]), name
    assert not view["sd"].flags.writeable and not view["gt"].flags.writeable
    copy["sd"][:] = 7  # a copy: the cache is untouched
    assert CacheDataset(cache)[5]["sd"].max() <= 1


@pytest.mark.parametrize("index", [1.5, 2.0, True, np.bool_(False), "1", None, [1], slice(0, 2)])
def test_indices_must_be_integers(cache, index):
    ds = CacheDataset(cache, arrays=["sd"])
    with pytest.raises(TypeError, match="indices must be integers") as excinfo:
        ds[index]
    one_line_message(excinfo)


def test_integer_indices_of_any_kind_and_range(cache):
    ds = CacheDataset(cache, arrays=["sd"])
    assert ds[np.int64(3)]["index"] == 3 and ds[np.uint8(3)]["index"] == 3
    assert ds[-1]["index"] == 69 and ds[-70]["index"] == 0
    for bad in (70, -71, np.int32(1000)):
        with pytest.raises(IndexError, match="out of range"):
            ds[bad]
    assert [item["index"] for item in ds] == list(range(70))  # iteration stops at IndexError


def test_transforms_are_applied_to_the_sample_dict(cache):
    seen = []

    def transforms(sample):
        seen.append(sorted(sample))
        return {"image": sample["sd"].astype(np.float32) * 2, "mask": sample["gt"], "index": sample["index"]}

    plain = CacheDataset(cache)[9]
    out = CacheDataset(cache, transforms=transforms)[9]
    assert seen == [["city", "directions", "gt", "index", "pose", "sample_id", "sd"]]
    assert set(out) == {"image", "mask", "index"} and out["index"] == 9
    assert np.array_equal(out["image"], plain["sd"] * 2.0) and np.array_equal(out["mask"], plain["gt"])


def test_torch_dataloader_with_a_tensor_transform(cache):
    torch = pytest.importorskip("torch")

    def to_tensors(sample):
        return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in sample.items()}

    ds = CacheDataset(cache, arrays=["sd", "gt"], transforms=to_tensors)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["sd"].shape == (4, 1, 200, 400) and batch["sd"].dtype == torch.uint8
    assert batch["index"].tolist() == [0, 1, 2, 3] and len(batch["city"]) == 4


def test_pickles_for_dataloader_workers(cache):
    ds = CacheDataset(cache, transforms=None)
    first = ds[3]
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._maps == {}
    again = clone[3]
    assert all(np.array_equal(first[k], again[k]) for k in ("sd", "gt", "directions"))


def test_an_old_format_cache_says_to_rebuild(tmp_path, cache, nuscenes_samples, boston_store, capsys):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(cache, old)
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["format_version"] = 1
    (old / "manifest.json").write_text(json.dumps(manifest))
    for attempt in (
        lambda: CacheDataset(old),
        lambda: read_manifest(old),
        lambda: build_cache(
            old, nuscenes_samples, {"boston-seaport": boston_store}, CONFIG, [BOSTON_MAP] * 70, progress=False
        ),
    ):
        with pytest.raises(CacheError) as excinfo:
            attempt()
        message = one_line_message(excinfo)
        assert "cache format 1 was written by an older sdprior" in message and "rebuild" in message
    status, _, err = run_cli(capsys, "cache", "verify", old)
    assert_one_line_error(status, err, "format 1", "rebuild")
    manifest["format_version"] = 99
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match="format 99 was written by another sdprior"):
        CacheDataset(old)


def test_importing_the_cache_package_loads_no_heavy_module():
    """``sdprior.cache`` itself (CacheDataset, the builder, the sample readers) imports numpy only at
    module level: pyarrow, OpenCV, tqdm and the map readers load when a cache is opened or built.
    ``sdprior/__init__`` is bypassed, so the check is of this package alone."""
    probe = (
        "import sys, types\n"
        f"package = types.ModuleType('sdprior'); package.__path__ = [{str(REPO / 'sdprior')!r}]\n"
        "package.__version__ = '0'; sys.modules['sdprior'] = package\n"
        "from sdprior.cache import CacheDataset, build_cache, select_samples\n"
        "heavy = {'torch', 'geopandas', 'pandas', 'pyarrow', 'cv2', 'tqdm', 'shapely', 'ijson'}\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & heavy))\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout
