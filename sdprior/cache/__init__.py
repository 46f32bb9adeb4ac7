"""Training caches: every sample's SD prior (and optional HD targets) rasterised once, stored in chunked
``.npy`` arrays readable by memory map in O(1) per sample.

Layout of a cache directory::

    manifest.json                configuration (raster spec, pose noise, chunk size, targets), store and
                                 HD-map hashes and paths, sample digest, per-array dtype/shape/encoding,
                                 and how the samples were selected (``selection``: e.g. a nuScenes split)
    index.parquet                one row per sample: index, sample_id, city, x, y, yaw_deg, hd_source,
                                 chunk, offset
    chunks/sd-00000.npy          (chunk_size, C, H, W) SD priors of samples 0..chunk_size-1
    chunks/gt-00000.npy          (chunk_size, 3, H, W) uint8 HD ground truth (only with an HD map)
    chunks/instances-00000.npy   (chunk_size, 3, H, W) uint16 instance ids (``instances=True``)
    chunks/directions-00000.npy  (chunk_size, 5, H, W) uint8: the 37 0/1 direction planes bit-packed
                                 along the plane axis (``directions=True``; unpacked by CacheDataset)
    chunks/00000.json            completion record: sample count, configuration digest, and size,
                                 sha256, stored dtype, shape and encoding of each array file
    .lock                        only while a build runs: its POSIX record locks (see ``lock``)

Each chunk's arrays are written atomically and its completion record last, so an interrupted build
never leaves a chunk that looks complete. One configuration owns a cache: a build of another is
refused; builds of the same one (shards, or the same command twice) share the chunks under per-chunk
locks. Rerunning the same command verifies every existing chunk in full and rebuilds exactly those that
are missing or damaged (as does ``repair_cache``); the last writer out removes what killed builds left.

Importing this package loads numpy only; the builder imports pyarrow, OpenCV and the map readers when
it runs.
"""

from .build import BuildSummary, build_cache, check_cache_target, check_shard, repair_cache
from .config import DEFAULT_CHUNK_SIZE, CacheConfig
from .dataset import CacheDataset
from .layout import FORMAT_VERSION, ArrayInfo, read_manifest
from .resources import DEFAULT_MAX_SAMPLES
from .samples import (
    AUTO,
    CacheSamples,
    av2_samples,
    lane_samples,
    nuscenes_samples,
    pose_file_samples,
    select_samples,
)
from .verify import VerifyReport, verify_cache

__all__ = [
    "AUTO",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_MAX_SAMPLES",
    "FORMAT_VERSION",
    "ArrayInfo",
    "BuildSummary",
    "CacheConfig",
    "CacheDataset",
    "CacheSamples",
    "VerifyReport",
    "av2_samples",
    "build_cache",
    "check_cache_target",
    "check_shard",
    "lane_samples",
    "nuscenes_samples",
    "pose_file_samples",
    "read_manifest",
    "repair_cache",
    "select_samples",
    "verify_cache",
]
