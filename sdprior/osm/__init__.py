"""OpenStreetMap extraction: category presets, readers (pyosmium, vector files), the extract job.

Importing this package loads numpy and shapely only; osmium, geopandas, pandas and pyproj are imported
by the functions that read or project.
"""

from __future__ import annotations

from .categories import CATEGORIES, CATEGORY_OF, PRESETS, category_of, resolve_categories
from .coverage import check_coverage
from .extract import (
    ExtractOptions,
    data_dir_stores,
    default_store,
    describe_options,
    embedded_osm_path,
    extract,
    extract_store,
)
from .osm_reader import OSM_SUFFIXES, RawWays, is_osm_file, read_osm_ways
from .vector_reader import VECTOR_SUFFIXES, is_vector_file, read_vector_ways

__all__ = [
    "CATEGORIES",
    "CATEGORY_OF",
    "OSM_SUFFIXES",
    "PRESETS",
    "VECTOR_SUFFIXES",
    "ExtractOptions",
    "RawWays",
    "category_of",
    "check_coverage",
    "data_dir_stores",
    "default_store",
    "describe_options",
    "embedded_osm_path",
    "extract",
    "extract_store",
    "is_osm_file",
    "is_vector_file",
    "read_osm_ways",
    "read_vector_ways",
    "resolve_categories",
]
