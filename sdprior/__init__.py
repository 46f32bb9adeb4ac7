"""sdprior: OpenStreetMap SD-map priors for online HD-map generation.

The library never imports torch. Public entry points are imported lazily, so ``import sdprior`` is
cheap and each command loads only what it uses::

    import sdprior
    gdf = sdprior.extract(city="boston-seaport")          # OSM -> city-frame SD-map store
    sdmap = sdprior.load_sdmap("boston-seaport.parquet")  # store -> SDMap
    rasters = sdprior.rasterize(sdmap, poses)             # (N, C, H, W) uint8 ego-frame priors
"""

from __future__ import annotations

from ._lazy import lazy_exports

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    "City": "sdprior.cities",
    "get_city": "sdprior.cities",
    "load_registry": "sdprior.cities",
    "extract": "sdprior.osm.extract",
    "SDMap": "sdprior.store",
    "load_sdmap": "sdprior.store",
    "rasterize": "sdprior.raster.sd",
    "rasterize_hdmap": "sdprior.raster.hd",
    "load_hdmap": "sdprior.hdmap",
    "CacheDataset": "sdprior.cache.dataset",
    "IoUAccumulator": "sdprior.metrics.iou",
    "APAccumulator": "sdprior.metrics.ap",
    "average_precision": "sdprior.metrics.ap",
    "SdpriorError": "sdprior.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
