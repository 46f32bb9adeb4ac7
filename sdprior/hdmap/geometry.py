"""Shapely helpers shared by the HD-map readers: make-valid unions, outlines, clipping (city frame, metres)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

Box = tuple[float, float, float, float]


def polygonal_parts(geoms: Iterable[BaseGeometry | None]) -> np.ndarray:
    """Valid, non-empty single Polygons of ``geoms``, after ``make_valid``.

    Self-intersecting rings become several polygons; the lines and points ``make_valid`` may emit
    for degenerate input (zero-area slivers) are dropped.
    """
    arr = np.asarray([g for g in geoms if g is not None], dtype=object)
    if arr.size == 0:
        return np.empty(0, dtype=object)
    arr = shapely.make_valid(arr)
    parts = shapely.get_parts(arr)
    # collections nest one level at most after make_valid; flatten again to reach their polygons
    parts = shapely.get_parts(parts)
    keep = (shapely.get_type_id(parts) == 3) & ~shapely.is_empty(parts)
    return parts[keep]


def union_polygons(polygons: Sequence[BaseGeometry]) -> BaseGeometry | None:
    """Valid union of polygons (``None`` when there is none)."""
    parts = polygonal_parts(polygons)
    if parts.size == 0:
        return None
    merged = shapely.make_valid(shapely.union_all(parts))
    polys = polygonal_parts([merged])
    if polys.size == 0:
        return None
    return polys[0] if polys.size == 1 else shapely.multipolygons(polys)


def outline_rings(geom: BaseGeometry | None) -> list[np.ndarray]:
    """Exterior and interior rings of every polygon part, each as a closed ``(K, 2)`` float64 array.

    Oriented as HDMapNet orients road boundaries: exteriors clockwise, holes counter-clockwise (the
    drivable side is then always on the right of the ring's direction).
    """
    if geom is None or geom.is_empty:
        return []
    rings: list[np.ndarray] = []
    for poly in shapely.orient_polygons(polygonal_parts([geom]), exterior_cw=True):
        rings.append(np.asarray(poly.exterior.coords, dtype=np.float64)[:, :2])
        rings.extend(np.asarray(hole.coords, dtype=np.float64)[:, :2] for hole in poly.interiors)
    return rings


def exterior_rings(geom: BaseGeometry | None) -> list[np.ndarray]:
    """Exterior ring of every polygon part, counter-clockwise (as HDMapNet orients crossings), closed."""
    if geom is None or geom.is_empty:
        return []
    polys = shapely.orient_polygons(polygonal_parts([geom]), exterior_cw=False)
    return [np.asarray(poly.exterior.coords, dtype=np.float64)[:, :2] for poly in polys]


def ccw_ring(ring: np.ndarray) -> np.ndarray:
    """A closed ring, reversed if needed so that it runs counter-clockwise."""
    ring = np.asarray(ring, dtype=np.float64)
    if not np.array_equal(ring[0], ring[-1]):
        ring = np.vstack([ring, ring[:1]])
    x, y = ring[:, 0], ring[:, 1]
    signed_area = 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))
    return ring if signed_area >= 0 else ring[::-1].copy()


def line_arrays(geoms: Iterable[BaseGeometry | None]) -> list[np.ndarray]:
    """Every LineString/LinearRing part of ``geoms`` with >= 2 points, as ``(K, 2)`` float64 arrays."""
    arr = np.asarray([g for g in geoms if g is not None and not g.is_empty], dtype=object)
    if arr.size == 0:
        return []
    parts = shapely.get_parts(shapely.get_parts(arr))
    parts = parts[np.isin(shapely.get_type_id(parts), (1, 2))]
    return [c for c in (np.asarray(p.coords, dtype=np.float64)[:, :2] for p in parts) if len(c) >= 2]


def clip_lines(lines: Sequence[np.ndarray], box: Box | None) -> list[np.ndarray]:
    """Parts of ``lines`` inside ``box`` (xmin, ymin, xmax, ymax); unchanged when ``box`` is None.

    Lines are cut, not polygons, so the box edge never appears as a fake boundary.
    """
    if box is None or not lines:
        return [np.asarray(line, dtype=np.float64) for line in lines]
    return line_arrays(shapely.clip_by_rect(to_linestrings(lines), *box))


def clip_typed(
    lines: Sequence[np.ndarray], kinds: Sequence[Any], box: Box | None
) -> tuple[list[np.ndarray], list[Any]]:
    """:func:`clip_lines` that carries one attribute per line over to each of its clipped parts."""
    if box is None:
        return list(lines), list(kinds)
    out_lines: list[np.ndarray] = []
    out_kinds: list[Any] = []
    for line, kind in zip(lines, kinds):
        parts = clip_lines([line], box)
        out_lines.extend(parts)
        out_kinds.extend([kind] * len(parts))
    return out_lines, out_kinds


def to_linestrings(lines: Sequence[np.ndarray]) -> np.ndarray:
    """Object array of shapely LineStrings, one per ``(K, 2)`` array."""
    out = np.empty(len(lines), dtype=object)
    for i, line in enumerate(lines):
        out[i] = shapely.linestrings(np.asarray(line, dtype=np.float64))
    return out


def longest_edges(poly: BaseGeometry, count: int = 2) -> list[np.ndarray]:
    """The ``count`` longest edges of a polygon's exterior, as 2-point arrays (in ring order)."""
    ring = np.asarray(poly.exterior.coords, dtype=np.float64)[:, :2]
    lengths = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    order = np.sort(np.argsort(lengths, kind="stable")[-count:])
    return [ring[i : i + 2].copy() for i in order]


def resample_polyline(line: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along ``line`` (ends kept)."""
    line = np.asarray(line, dtype=np.float64)
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    line = line[np.concatenate([[True], seg > 0])]  # np.interp needs increasing arc lengths
    seg = seg[seg > 0]
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(line[:1], count, axis=0)
    target = np.linspace(0.0, s[-1], count)
    return np.column_stack([np.interp(target, s, line[:, 0]), np.interp(target, s, line[:, 1])])


def sample_polylines(lines: Sequence[np.ndarray], spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing_m`` metres along each polyline (ends included) and the index of their line."""
    pts, owner = [], []
    for i, geom in enumerate(to_linestrings(lines)):
        length = geom.length
        if length <= 0:
            continue
        count = max(int(math.ceil(length / spacing_m)) + 1, 2)
        pts.append(shapely.get_coordinates(shapely.line_interpolate_point(geom, np.linspace(0.0, length, count))))
        owner.append(np.full(count, i))
    if not pts:
        return np.empty((0, 2)), np.empty(0, dtype=int)
    return np.concatenate(pts), np.concatenate(owner)
