"""SD↔HD alignment: how far OSM centre lines lie from an HD map, and a robust fit that corrects it.

Modules (``import sdprior.align`` loads numpy and shapely only; OpenCV and geopandas are imported by
the functions that draw or write):

- :mod:`~sdprior.align.core`: :func:`align` -> :class:`AlignmentReport` (statistics before/after a fit).
- :mod:`~sdprior.align.icp`: :func:`fit_icp` (trimmed / Huber ICP onto HD polylines).
- :mod:`~sdprior.align.transform`: :class:`Similarity2D`, :func:`fit_similarity` (closed-form Umeyama).
- :mod:`~sdprior.align.geometry`: the segment index it measures with, the HD region, road-centre estimate.
- :mod:`~sdprior.align.apply`: :func:`write_aligned_store` (the corrected SD store).
- :mod:`~sdprior.align.render`: :func:`render_alignment_png` (SD over HD, before and after).
"""

from __future__ import annotations

from .apply import write_aligned_store
from .core import (
    DEFAULT_GRID_CELLS,
    DEFAULT_MARGIN_M,
    DEFAULT_REACH_M,
    DEFAULT_SPACING_M,
    REFERENCES,
    AlignmentReport,
    align,
)
from .icp import DEFAULT_HUBER_M, DEFAULT_MAX_DISTANCE_M, DEFAULT_TRIM, ROBUST_KINDS, ICPResult, fit_icp
from .render import render_alignment_png
from .transform import FIT_KINDS, Similarity2D, fit_similarity

__all__ = [
    "DEFAULT_GRID_CELLS",
    "DEFAULT_HUBER_M",
    "DEFAULT_MARGIN_M",
    "DEFAULT_MAX_DISTANCE_M",
    "DEFAULT_REACH_M",
    "DEFAULT_SPACING_M",
    "DEFAULT_TRIM",
    "FIT_KINDS",
    "REFERENCES",
    "ROBUST_KINDS",
    "AlignmentReport",
    "ICPResult",
    "Similarity2D",
    "align",
    "fit_icp",
    "fit_similarity",
    "render_alignment_png",
    "write_aligned_store",
]
