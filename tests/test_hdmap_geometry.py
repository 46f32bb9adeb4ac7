"""The HD readers' shapely helpers: make-valid unions, oriented rings, clipping that carries attributes."""

from __future__ import annotations

import numpy as np
import shapely

from sdprior.geometry import rings_of
from sdprior.hdmap.geometry import (
    ccw_ring,
    clip_lines,
    clip_typed,
    exterior_rings,
    line_arrays,
    longest_edges,
    outline_rings,
    polygonal_parts,
    union_polygons,
)


def _signed_area(ring: np.ndarray) -> float:
    return 0.5 * float(np.dot(ring[:-1, 0], ring[1:, 1]) - np.dot(ring[1:, 0], ring[:-1, 1]))


SQUARE_CW = np.array([[0.0, 0.0], [0.0, 4.0], [4.0, 4.0], [4.0, 0.0]])


def test_ccw_ring_closes_and_turns():
    ring = ccw_ring(SQUARE_CW)
    assert np.array_equal(ring[0], ring[-1]) and len(ring) == 5 and _signed_area(ring) > 0
    assert np.array_equal(ring[0], SQUARE_CW[0])  # same start point, reversed order
    again = ccw_ring(ring)
    assert np.array_equal(again, ring)  # already counter-clockwise: unchanged
    short = ccw_ring(np.array([[0.0, 0.0], [1.0, 0.0]]))  # degenerate: closed, kept as is
    assert short.tolist() == [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]


def test_union_repairs_and_merges():
    bowtie = shapely.Polygon([(0, 0), (10, 10), (10, 0), (0, 10)])
    square = shapely.Polygon([(20, 0), (30, 0), (30, 10), (20, 10)])
    overlapping = shapely.Polygon([(25, 0), (35, 0), (35, 10), (25, 10)])
    parts = polygonal_parts([bowtie, None, square])
    assert len(parts) == 3 and all(p.is_valid for p in parts)  # the bow-tie becomes two triangles
    union = union_polygons([bowtie, square, overlapping])
    assert union.is_valid and union.geom_type == "MultiPolygon" and len(union.geoms) == 3
    assert np.isclose(union.area, 50.0 + 150.0)
    assert union_polygons([]) is None and union_polygons([shapely.Polygon([(0, 0), (1, 1), (2, 2)])]) is None


def test_outline_and_exterior_ring_orientation():
    holed = shapely.Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], [[(4, 4), (6, 4), (6, 6), (4, 6)]])
    rings = outline_rings(holed)
    assert len(rings) == 2 and all(np.array_equal(r[0], r[-1]) for r in rings)
    assert _signed_area(rings[0]) < 0 < _signed_area(rings[1])  # HDMapNet: exterior clockwise, hole counter-clockwise
    assert all(np.array_equal(a, b[::-1]) for a, b in zip(rings, rings_of(holed)))  # rings_of's order, reversed
    (outer,) = exterior_rings(holed)
    assert _signed_area(outer) > 0 and np.isclose(_signed_area(outer), 100.0)
    assert outline_rings(None) == [] and exterior_rings(shapely.Polygon()) == []


def test_clip_typed_carries_attributes_to_each_part():
    zigzag = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])  # leaves and re-enters the box
    inside = np.array([[1.0, 5.0], [2.0, 5.0]])
    outside = np.array([[50.0, 50.0], [60.0, 50.0]])
    box = (-1.0, -1.0, 5.0, 11.0)
    lines, kinds = clip_typed([zigzag, inside, outside], ["a", "b", "c"], box)
    assert kinds == ["a", "a", "b"]
    assert [line.tolist() for line in lines] == [[[0.0, 0.0], [5.0, 0.0]], [[5.0, 10.0], [0.0, 10.0]], inside.tolist()]
    assert [line.tolist() for line in clip_lines([zigzag, inside, outside], box)] == [line.tolist() for line in lines]
    same, same_kinds = clip_typed([zigzag], ["a"], None)
    assert same_kinds == ["a"] and same[0] is zigzag
    assert clip_typed([], [], box) == ([], [])
    # a line touching the box in one point only gives no part
    assert clip_lines([np.array([[5.0, 20.0], [5.0, 11.0]])], box) == []


def test_line_arrays_and_longest_edges():
    geoms = [
        None,
        shapely.MultiLineString([[(0, 0), (1, 0)], [(2, 0), (3, 0)]]),
        shapely.Point(0, 0),
        shapely.LineString(),
    ]
    assert [a.tolist() for a in line_arrays(geoms)] == [[[0.0, 0.0], [1.0, 0.0]], [[2.0, 0.0], [3.0, 0.0]]]
    crossing = shapely.Polygon([(0, 0), (8, 0), (8, 3), (0, 3)])
    edges = longest_edges(crossing)
    assert [e.tolist() for e in edges] == [[[0.0, 0.0], [8.0, 0.0]], [[8.0, 3.0], [0.0, 3.0]]]
