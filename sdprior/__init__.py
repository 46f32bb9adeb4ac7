"""sdprior: OpenStreetMap SD-map priors for online HD-map generation.

The public API, re-exported explicitly (IDEs and type checkers see every name)::

    import sdprior
    sdmap = sdprior.extract(city="boston-seaport")            # OSM -> city-frame SDMap
    sdprior.write_sdmap_store(sdmap, "boston-seaport.parquet")  # SDMap -> store
    sdmap = sdprior.load_sdmap("boston-seaport.parquet")      # store -> SDMap
    rasters = sdprior.rasterize(sdmap, poses)                 # (N, C, H, W) uint8 ego-frame priors

``import sdprior`` loads neither torch (the library never imports it) nor geopandas nor pandas: every
DataLoader worker and DDP rank imports it, so the modules here import their heavy dependencies inside
the functions that use them.
"""

from __future__ import annotations

__version__ = "0.2.0"

from .cache.dataset import CacheDataset as CacheDataset
from .cities import City as City
from .cities import get_city as get_city
from .cities import load_registry as load_registry
from .classes import CLASSES as CLASSES
from .errors import ConfigError as ConfigError
from .errors import SdpriorError as SdpriorError
from .grid import EgoGrid as EgoGrid
from .grid import PoseNoise as PoseNoise
from .grid import RasterSpec as RasterSpec
from .hdmap import load_hdmap as load_hdmap
from .metrics.ap import APAccumulator as APAccumulator
from .metrics.ap import average_precision as average_precision
from .metrics.evaluation import Evaluator as Evaluator
from .metrics.evaluation import evaluate as evaluate
from .metrics.iou import IoUAccumulator as IoUAccumulator
from .osm.extract import extract as extract
from .raster.hd import HDRaster as HDRaster
from .raster.hd import rasterize_hdmap as rasterize_hdmap
from .raster.sd import rasterize as rasterize
from .store import SDMap as SDMap
from .store import load_sdmap as load_sdmap
from .store import write_sdmap_store as write_sdmap_store

__all__ = [
    "CLASSES",
    "APAccumulator",
    "CacheDataset",
    "City",
    "ConfigError",
    "EgoGrid",
    "Evaluator",
    "HDRaster",
    "IoUAccumulator",
    "PoseNoise",
    "RasterSpec",
    "SDMap",
    "SdpriorError",
    "__version__",
    "average_precision",
    "evaluate",
    "extract",
    "get_city",
    "load_hdmap",
    "load_registry",
    "load_sdmap",
    "rasterize",
    "rasterize_hdmap",
    "write_sdmap_store",
]
