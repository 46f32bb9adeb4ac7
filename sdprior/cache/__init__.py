"""Training caches: every sample's SD prior (and optional HD ground truth) rasterised once, stored in
chunked ``.npy`` arrays readable by memory map in O(1) per sample.

Layout of a cache directory::

    manifest.json          configuration, store/map hashes, sample digest, chunk size, array shapes
    index.parquet          one row per sample: index, sample_id, city, x, y, yaw_deg, chunk, offset
    chunks/sd-00000.npy    (chunk_size, C, H, W) SD rasters of samples 0..chunk_size-1
    chunks/gt-00000.npy    (chunk_size, 3, H, W) HD ground truth (only with an HD map)
    chunks/00000.json      completion record: sample count and sha256 of each array file

Each chunk's arrays are written atomically and its completion record last, so an interrupted build
never leaves a chunk that looks complete; rerunning the same command finishes the missing chunks.
"""

from .build import CacheConfig, build_cache, read_manifest, verify_cache
from .dataset import CacheDataset

__all__ = ["CacheConfig", "CacheDataset", "build_cache", "read_manifest", "verify_cache"]
