"""Write an SD-map store corrected by an alignment transform (city frame)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ..atomicio import check_writable
from .core import AlignmentReport

if TYPE_CHECKING:  # geopandas: imported where the store is written
    from ..store import SDMap


def write_aligned_store(sdmap: SDMap, report: AlignmentReport, out: str | Path) -> SDMap:
    """Write ``sdmap`` moved by ``report.transform`` (:meth:`SDMap.transformed <sdprior.store.SDMap.transformed>`,
    ``length_m`` updated) to ``out`` (GeoParquet, atomically); return the written map.

    The store's metadata is the source's, plus ``alignment``: the fit kind, reference, transform
    parameters and 3×3 matrix, the HD map it was fitted to, the source store's sha256 and the
    residual statistics before and after the fit.
    """
    from ..store import write_sdmap_store

    check_writable(out)
    alignment = {
        "fit": report.fit,
        "reference": report.reference,
        "transform": report.transform.to_dict(),
        "hdmap": report.hdmap.get("source"),
        "source_store": report.sdmap.get("source"),
        "source_sha256": report.sdmap.get("sha256"),
        "residuals_before": report.stats["before"],
        "residuals_after": report.stats.get("after", report.stats["before"]),
    }
    moved = sdmap.transformed(report.transform.apply, {**sdmap.metadata, "alignment": alignment})
    return write_sdmap_store(moved, out)
