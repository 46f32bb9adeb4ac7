"""The alignment's geometry: the segment index it measures with, the HD map's region and its road centres
(city frame, metres)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from ..geometry import SegmentIndex, to_linestrings
from ..hdmap.model import HDMap

#: lane types left out of the alignment references (bike lanes lie outside the carriageway)
NON_CARRIAGEWAY_TYPES = frozenset({"BIKE", "PEDESTRIAN"})


def line_index(lines: Sequence[np.ndarray]) -> SegmentIndex:
    """The :class:`~sdprior.geometry.SegmentIndex` the alignment measures with: every 2-point segment of
    ``lines`` as it is (never cut), so nearest points are found on the very segments of the lines."""
    return SegmentIndex.build(lines, max_piece_m=None)


def carriageway_lanes(hdmap: HDMap) -> list[np.ndarray]:
    """Lane centre lines of the carriageway (bike and pedestrian lanes left out)."""
    return [line for line, kind in zip(hdmap.lane_centerlines, hdmap.lane_types) if kind not in NON_CARRIAGEWAY_TYPES]


def hd_region(hdmap: HDMap, margin_m: float = 3.0, reach_m: float = 10.0) -> BaseGeometry:
    """Where the HD map can judge an SD line: within ``reach_m`` of a lane centre line and inside the
    drivable area grown by ``margin_m`` (the bounds box when the map has no drivable area)."""
    lanes = carriageway_lanes(hdmap) or hdmap.lane_centerlines
    near_lanes = shapely.union_all(shapely.buffer(to_linestrings(lanes), reach_m, quad_segs=4)) if lanes else None
    area = (
        hdmap.drivable_area.buffer(margin_m, quad_segs=4)
        if hdmap.drivable_area is not None
        else shapely.box(*hdmap.bounds)
    )
    region = area if near_lanes is None else shapely.intersection(area, near_lanes)
    shapely.prepare(region)
    return region


def road_centre_lines(
    hdmap: HDMap,
    spacing_m: float = 1.0,
    half_width_m: float = 15.0,
    lane_gap_m: float = 5.0,
    parallel_deg: float = 30.0,
) -> list[np.ndarray]:
    """Carriageway centre lines estimated from the lane centre lines: what an OSM way should follow.

    At every ``spacing_m`` along each carriageway lane, a cross-section of ±``half_width_m`` is cut
    perpendicular to it; the lane centre lines it meets that run (anti)parallel within
    ``parallel_deg`` are sorted by lateral offset, the run of neighbours (gaps ≤ ``lane_gap_m``)
    containing the lane itself is the carriageway, and the midpoint of its two outermost lanes is the
    road centre — the painted centre line of a two-way road with as many lanes each way, the middle
    of a one-way road. Returned as short polylines (one per lane, in lane order).
    """
    lanes = carriageway_lanes(hdmap)
    if not lanes:
        return []
    stations = [_stations(line, spacing_m) for line in lanes]
    pts = np.concatenate([st[0] for st in stations])
    normals = np.concatenate([st[1] for st in stations])
    headings = np.concatenate([st[2] for st in stations])
    owner = np.concatenate([np.full(len(st[0]), i) for i, st in enumerate(stations)])
    if len(pts) == 0:
        return []
    # every lane as 2-point segments: the crossings are then solved in closed form with numpy
    index = line_index(lanes)
    cuts = shapely.linestrings(np.stack([pts - half_width_m * normals, pts + half_width_m * normals], axis=1))
    sec, piece = index.query_geometries(cuts, "intersects")
    seg_a, seg_e = index.starts[piece], index.ends[piece] - index.starts[piece]
    n, e, ap = normals[sec], seg_e, seg_a - pts[sec]
    denom = n[:, 0] * e[:, 1] - n[:, 1] * e[:, 0]
    offsets = (ap[:, 0] * e[:, 1] - ap[:, 1] * e[:, 0]) / np.where(denom != 0, denom, 1.0)
    # keep crossed lanes running parallel or anti-parallel to the station's own lane
    elen = np.hypot(e[:, 0], e[:, 1])
    cos = np.abs((e * headings[sec]).sum(axis=1)) / np.where(elen > 0, elen, 1.0)
    ok = (denom != 0) & (elen > 0) & (cos >= math.cos(math.radians(parallel_deg)))
    sec, offsets = sec[ok], offsets[ok]
    station, middle = _carriageway_middles(sec, offsets, lane_gap_m)
    centres = pts[station] + normals[station] * middle[:, None]
    lane_of = owner[station]
    splits = np.flatnonzero(np.diff(lane_of)) + 1
    return [c for c in np.split(centres, splits) if len(c) >= 2]


def _stations(line: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``spacing_m`` along ``line`` with unit left normals and unit headings."""
    geom = shapely.linestrings(np.asarray(line, dtype=np.float64))
    length = geom.length
    if length <= 0:
        return np.empty((0, 2)), np.empty((0, 2)), np.empty((0, 2))
    s = np.linspace(0.0, length, max(int(math.ceil(length / spacing_m)) + 1, 2))
    pts = shapely.get_coordinates(shapely.line_interpolate_point(geom, s))
    a = shapely.get_coordinates(shapely.line_interpolate_point(geom, np.minimum(s + 0.5, length)))
    b = shapely.get_coordinates(shapely.line_interpolate_point(geom, np.maximum(s - 0.5, 0.0)))
    h = a - b
    h /= np.maximum(np.hypot(h[:, 0], h[:, 1]), 1e-12)[:, None]
    return pts, np.column_stack([-h[:, 1], h[:, 0]]), h


def _carriageway_middles(station: np.ndarray, offsets: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Per station: the middle of the run of lateral offsets (gaps ≤ ``gap``) holding the one nearest 0.

    Vectorised over all stations: sort by (station, offset), cut runs where the station changes or
    the gap is too wide, find each station's own run and take (min + max) / 2 of it.
    """
    if station.size == 0:
        return np.empty(0, dtype=int), np.empty(0)
    order = np.lexsort((offsets, station))
    st, off = station[order], offsets[order]
    new_run = np.concatenate([[True], (np.diff(st) != 0) | (np.diff(off) > gap)])
    run = np.cumsum(new_run) - 1
    starts = np.flatnonzero(new_run)
    run_lo = off[starts]
    run_hi = off[np.concatenate([starts[1:] - 1, [len(off) - 1]])]
    # each station's own lane: its offset nearest to zero
    by_abs = np.lexsort((np.abs(off), st))
    first = np.concatenate([[True], np.diff(st[by_abs]) != 0])
    own = by_abs[first]
    return st[own], 0.5 * (run_lo[run[own]] + run_hi[run[own]])
