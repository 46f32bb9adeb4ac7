"""Write an SD-map store corrected by an alignment transform (city frame)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import shapely

from ..atomicio import check_writable
from ..store import SDMap, write_store
from .transform import Similarity2D


def transform_sdmap(sdmap: SDMap, transform: Similarity2D) -> SDMap:
    """A copy of ``sdmap`` with every geometry transformed (``length_m`` updated when present)."""
    gdf = sdmap.gdf.copy()
    geoms = np.asarray(gdf.geometry.values, dtype=object)
    gdf = gdf.set_geometry(shapely.transform(geoms, transform.apply), crs=sdmap.gdf.crs)
    if "length_m" in gdf.columns:
        gdf["length_m"] = shapely.length(np.asarray(gdf.geometry.values, dtype=object))
    return SDMap(gdf, dict(sdmap.metadata))


def write_aligned_store(sdmap: SDMap, report: Any, out: str | Path) -> SDMap:
    """Write ``sdmap`` moved by ``report.transform`` to ``out`` (GeoParquet, atomically).

    The store's metadata is the source's, plus ``alignment``: the fit kind, reference, transform
    parameters and 3×3 matrix, the HD map it was fitted to, the source store's sha256 and the
    residual statistics before and after the fit.
    """
    check_writable(out)
    moved = transform_sdmap(sdmap, report.transform)
    moved.metadata["alignment"] = {
        "fit": report.fit,
        "reference": report.reference,
        "transform": report.transform.as_dict(),
        "hdmap": report.hdmap.get("source"),
        "source_store": report.sdmap.get("source"),
        "source_sha256": report.sdmap.get("sha256"),
        "residuals_before": report.stats["before"],
        "residuals_after": report.stats.get("after", report.stats["before"]),
    }
    write_store(moved.gdf, out, moved.metadata)
    moved.path = Path(out)
    return moved
