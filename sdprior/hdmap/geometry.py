"""Shapely helpers shared by the HD-map readers: make-valid unions, outlines, clipping (city frame, metres).

Polyline sampling, rings and linestring building are :mod:`sdprior.geometry`'s; this module adds what
only the HD readers need.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TypeVar

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from ..geometry import rings_of, to_linestrings

#: (xmin, ymin, xmax, ymax), city-frame metres
Box = tuple[float, float, float, float]

T = TypeVar("T")

_POLYGON = 3
_LINE_TYPES = (1, 2)  # LineString, LinearRing


def polygonal_parts(geoms: Iterable[BaseGeometry | None]) -> np.ndarray:
    """Valid, non-empty single Polygons of ``geoms``, after ``make_valid``.

    Self-intersecting rings become several polygons; the lines and points ``make_valid`` may emit
    for degenerate input (zero-area slivers) are dropped.
    """
    arr = np.asarray([g for g in geoms if g is not None], dtype=object)
    if arr.size == 0:
        return np.empty(0, dtype=object)
    arr = shapely.make_valid(arr)
    # collections nest one level at most after make_valid; flatten twice to reach their polygons
    parts = shapely.get_parts(shapely.get_parts(arr))
    keep = (shapely.get_type_id(parts) == _POLYGON) & ~shapely.is_empty(parts)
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
    drivable side is then always on the right of the ring's direction) — the reverse of
    :func:`~sdprior.geometry.rings_of`'s canonical order.
    """
    if geom is None or geom.is_empty:
        return []
    return [np.ascontiguousarray(ring[::-1]) for part in polygonal_parts([geom]) for ring in rings_of(part)]


def exterior_rings(geom: BaseGeometry | None) -> list[np.ndarray]:
    """Exterior ring of every polygon part, counter-clockwise (as HDMapNet orients crossings), closed."""
    if geom is None or geom.is_empty:
        return []
    return [rings_of(part)[0] for part in polygonal_parts([geom])]


def ccw_ring(ring: np.ndarray) -> np.ndarray:
    """A closed ring, reversed if needed so that it runs counter-clockwise (``shapely.is_ccw``)."""
    ring = np.asarray(ring, dtype=np.float64)
    if not np.array_equal(ring[0], ring[-1]):
        ring = np.vstack([ring, ring[:1]])
    if len(ring) < 4 or shapely.is_ccw(shapely.linestrings(ring)):
        return ring
    return ring[::-1].copy()


def _line_parts(geoms: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Every LineString/LinearRing part of ``geoms`` with >= 2 points, as ``(K, 2)`` float64 arrays, and
    the index in ``geoms`` each part comes from."""
    parts, owner = shapely.get_parts(geoms, return_index=True)
    # a clipped line can be a collection of lines and points: flatten once more
    parts, inner = shapely.get_parts(parts, return_index=True)
    owner = owner[inner]
    keep = np.isin(shapely.get_type_id(parts), _LINE_TYPES) & ~shapely.is_empty(parts)
    arrays, owners = [], []
    for part, i in zip(parts[keep], owner[keep]):
        coords = np.asarray(part.coords, dtype=np.float64)[:, :2]
        if len(coords) >= 2:
            arrays.append(coords)
            owners.append(i)
    return arrays, np.asarray(owners, dtype=np.int64)


def line_arrays(geoms: Iterable[BaseGeometry | None]) -> list[np.ndarray]:
    """Every LineString/LinearRing part of ``geoms`` with >= 2 points, as ``(K, 2)`` float64 arrays."""
    arr = np.asarray([g for g in geoms if g is not None and not g.is_empty], dtype=object)
    if arr.size == 0:
        return []
    return _line_parts(arr)[0]


def clip_lines(lines: Sequence[np.ndarray], box: Box | None) -> list[np.ndarray]:
    """Parts of ``lines`` inside ``box`` (xmin, ymin, xmax, ymax); unchanged when ``box`` is None.

    Lines are cut, not polygons, so the box edge never appears as a fake boundary.
    """
    return clip_typed(lines, [None] * len(lines), box)[0]


def clip_typed(lines: Sequence[np.ndarray], kinds: Sequence[T], box: Box | None) -> tuple[list[np.ndarray], list[T]]:
    """:func:`clip_lines` that carries one attribute per line over to each of its clipped parts
    (one vectorised ``clip_by_rect`` for all lines)."""
    if box is None:
        return [np.asarray(line, dtype=np.float64) for line in lines], list(kinds)
    if not lines:
        return [], []
    clipped = shapely.clip_by_rect(to_linestrings(lines), *box)
    arrays, owner = _line_parts(clipped)
    return arrays, [kinds[i] for i in owner]


def longest_edges(poly: BaseGeometry, count: int = 2) -> list[np.ndarray]:
    """The ``count`` longest edges of a polygon's exterior, as 2-point arrays (in ring order)."""
    ring = np.asarray(poly.exterior.coords, dtype=np.float64)[:, :2]
    lengths = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    order = np.sort(np.argsort(lengths, kind="stable")[-count:])
    return [ring[i : i + 2].copy() for i in order]
