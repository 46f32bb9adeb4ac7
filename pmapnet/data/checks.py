"""What a run or an evaluation checks of its data before it trusts it: the caches' chunks against their
manifests (:func:`verify_caches`), and that the SD prior as the model will see it covers the samples
(:func:`check_sd_coverage`)."""

from __future__ import annotations

import time
import warnings

import numpy as np

from sdprior.cache import CacheDataset

from ..errors import DataError
from .dataset import MapDataset

#: samples drawn to measure the SD prior's coverage (evenly spaced over the dataset)
COVERAGE_SAMPLES = 64
#: above this fraction of empty SD rasters the prior "misses the map"
EMPTY_LIMIT = 0.5


def verify_caches(*caches: tuple[CacheDataset, str]) -> float:
    """Check every chunk and the index of each ``(cache, role)`` against its manifest (sizes, sha256, dtype,
    shape: ``sdprior cache verify``); DataError (one line) naming the first problem. Returns the seconds."""
    from sdprior.cache import verify_cache

    start = time.perf_counter()
    for cache, role in caches:
        report = verify_cache(cache.path, progress=False)
        problem = None
        if report["corrupt"]:
            bad = report["corrupt"][0]
            problem = (
                f"chunk {bad['chunk']}" + (f" ({bad['array']})" if bad.get("array") else "") + f": {bad['problem']}"
            )
        elif report["missing"]:
            problem = f"chunk {report['missing'][0]} is missing"
        elif report["problems"]:
            problem = report["problems"][0]
        if problem is not None:
            raise DataError(
                f"{role} cache {cache.path} is damaged: {problem}; rebuild it with the same 'sdprior cache' command "
                "(data.verify = false skips this check)"
            )
    return time.perf_counter() - start


def empty_fraction(dataset: MapDataset, epoch: int = 0, samples: int = COVERAGE_SAMPLES, cached: bool = False) -> float:
    """The fraction of (up to ``samples`` evenly spaced) samples whose SD raster is all zero, as ``dataset``
    gives it at ``epoch`` (``cached``: the cache's own rasters instead)."""
    n = len(dataset)
    picks = np.unique(np.linspace(0, n - 1, min(samples, n)).round().astype(int))
    empty = 0
    for i in picks:
        raster = dataset.cache[int(i)]["sd"] if cached else dataset.sd_raster(int(i), epoch).numpy()
        empty += not np.any(np.asarray(raster))
    return empty / len(picks)


def check_sd_coverage(dataset: MapDataset, what: str, cause: str, epoch: int = 0) -> float:
    """Refuse a SD input that misses the map: when most samples' SD rasters are empty as the model would
    see them although the cache's own rasters are not (noise or a shift moved the map off the patches),
    a one-line DataError naming ``cause``; when the cache's own rasters are mostly empty too (the SD map
    does not cover the area), a loud warning. Returns the empty fraction of the input."""
    seen = empty_fraction(dataset, epoch)
    if seen <= EMPTY_LIMIT:
        return seen
    cached = empty_fraction(dataset, cached=True)
    count = min(COVERAGE_SAMPLES, len(dataset))
    if cached <= EMPTY_LIMIT:
        raise DataError(
            f"the SD prior is empty in {100 * seen:.0f}% of {count} {what} samples as the model would see it "
            f"(the cached rasters: {100 * cached:.0f}%): {cause} moves the SD map off the patches"
        )
    warnings.warn(
        f"the SD prior is empty in {100 * seen:.0f}% of {count} {what} samples (the cache's own rasters too): "
        "the SD map does not cover most of these poses; results 'with SD' are mostly without it",
        stacklevel=2,
    )
    return seen
