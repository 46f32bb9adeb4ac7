"""Planar geometry shared by every module (city or ego frame, metres): polyline sampling, rings and one
segment index with box queries and nearest-point queries."""

from __future__ import annotations

from .polylines import resample_by_count, resample_by_step, rings_of, sample_polylines, to_linestrings
from .segments import MAX_PIECE_M, SegmentIndex

__all__ = [
    "MAX_PIECE_M",
    "SegmentIndex",
    "resample_by_count",
    "resample_by_step",
    "rings_of",
    "sample_polylines",
    "to_linestrings",
]
