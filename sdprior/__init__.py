"""sdprior: OpenStreetMap SD-map priors for online HD-map generation.

The library never imports torch. Public entry points are imported lazily, so ``import sdprior`` is
cheap and each command loads only what it uses::

    import sdprior
    gdf = sdprior.extract(city="boston-seaport")          # OSM -> city-frame SD-map store
    sdmap = sdprior.load_sdmap("boston-seaport.parquet")  # store -> SDMap
    rasters = sdprior.rasterize(sdmap, poses)             # (N, C, H, W) uint8 ego-frame priors
"""

from __future__ import annotations

import importlib
from typing import Any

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
    "SdpriorError": "sdprior.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sdprior' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
