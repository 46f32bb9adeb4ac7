"""Polylines as (K, 2) float64 arrays (metres): resampling by count or by step, points along many lines,
rings of (multi)polygons. Vectorised with shapely 2 where it does the job."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry


def _clean(line: Any) -> tuple[np.ndarray, np.ndarray]:
    """Points without consecutive duplicates and their cumulative arc length (np.interp needs it increasing)."""
    pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return pts.copy(), np.zeros(len(pts))
    seg = np.hypot(*np.diff(pts, axis=0).T)
    pts = pts[np.concatenate([[True], seg > 0])]
    return pts, np.concatenate([[0.0], np.cumsum(seg[seg > 0])])


def _at(pts: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])])


def resample_by_count(line: Any, count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along ``line`` (both ends kept).

    A zero-length line gives ``count`` copies of its point.
    """
    pts, s = _clean(line)
    if len(pts) == 0:
        return np.zeros((0, 2))
    if s[-1] <= 0:
        return np.repeat(pts[:1], count, axis=0)
    return _at(pts, s, np.linspace(0.0, s[-1], count))


def resample_by_step(line: Any, step_m: float) -> np.ndarray:
    """Points every ``step_m`` metres along ``line`` from its first point, plus its last point.

    A single point (or a zero-length line) gives one point.
    """
    pts, s = _clean(line)
    if len(pts) < 2:
        return pts[:1].copy()
    t = np.arange(int(np.floor(s[-1] / step_m)) + 1) * step_m
    if s[-1] - t[-1] > 1e-9:
        t = np.append(t, s[-1])
    return _at(pts, s, t)


def to_linestrings(lines: Sequence[Any]) -> np.ndarray:
    """Object array of shapely LineStrings, one per (K, 2) array (K >= 2), built in one vectorised call."""
    arrays = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
    if not arrays:
        return np.empty(0, dtype=object)
    counts = np.array([len(a) for a in arrays])
    return shapely.linestrings(np.concatenate(arrays), indices=np.repeat(np.arange(len(arrays)), counts))


def sample_polylines(lines: Sequence[Any], spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing_m`` metres along each polyline (both ends included: ``ceil(L / spacing) + 1``
    evenly spaced points) and the index of the line each point lies on. Zero-length lines give none."""
    pts, owner = [], []
    for i, line in enumerate(lines):
        clean, s = _clean(line)
        if len(clean) < 2 or s[-1] <= 0:
            continue
        count = max(int(math.ceil(s[-1] / spacing_m)) + 1, 2)
        pts.append(_at(clean, s, np.linspace(0.0, s[-1], count)))
        owner.append(np.full(count, i))
    if not pts:
        return np.empty((0, 2)), np.empty(0, dtype=int)
    return np.concatenate(pts), np.concatenate(owner)


def rings_of(geometry: BaseGeometry) -> list[np.ndarray]:
    """Every ring (exterior and holes) of a (multi)polygon as a closed (K, 2) array, exteriors
    counter-clockwise and holes clockwise (shapely's ``orient_polygons``-style canonical order)."""
    polygons = shapely.get_parts(geometry)
    out: list[np.ndarray] = []
    for polygon in polygons:
        if polygon.is_empty or polygon.geom_type != "Polygon":
            continue
        rings = [polygon.exterior, *polygon.interiors]
        for k, ring in enumerate(rings):
            coords = np.asarray(ring.coords, dtype=np.float64)[:, :2]
            ccw = bool(shapely.is_ccw(ring))
            if ccw != (k == 0):
                coords = coords[::-1].copy()
            out.append(coords)
    return out
