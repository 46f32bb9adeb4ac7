"""Argoverse 2 log map reader (``<log>/map/log_map_archive_<log>____<CITY>_city_<n>.json``).

The archive is a JSON object with ``lane_segments`` (id -> {left_lane_boundary, right_lane_boundary:
lists of {x, y, z}, left/right_lane_mark_type, lane_type, is_intersection, ...}),
``pedestrian_crossings`` (id -> {edge1, edge2}) and ``drivable_areas`` (id -> {area_boundary}).
Coordinates are already in the AV2 city frame (metres, x east, y north); z is dropped. The city code
(e.g. ``PIT``) comes from the file name (:func:`parse_archive_name`, checked against the city registry
:mod:`sdprior.cities`); :func:`find_archive` finds a log's archive.

Classes, following the AV2 ground truth of the MapTR family (MapTR, StreamMapNet), on which
P-MapNet's AV2 experiments build:

``divider``
    lane boundaries with a painted mark (``*_lane_mark_type != "NONE"``; ``include_unmarked=True``
    keeps the virtual, unpainted ones too), de-duplicated and without those lying on the drivable-area
    outline. Neighbouring lanes share a boundary, often with identical points, sometimes split
    differently or reversed: a boundary counts as a duplicate when at least 90 % of its points
    (sampled every metre) lie within ``dedupe_tol_m`` of boundaries already kept (longest first).
    MapTR/StreamMapNet instead test whether 0.3 m buffers overlap by more than 0.2 x the shorter
    length; the point test is the same idea, vectorised and independent of the buffer's area.
    A boundary lies on the outline when at least half its sampled points are within
    ``boundary_tol_m`` of it (the road edge is drawn as ``boundary`` only).
``ped_crossing``
    ``"outline"``: the crossing polygon edge1 + reversed edge2 (the devkit's polygon), closed and
    turned counter-clockwise where needed (as HDMapNet orients crossings);
    ``"edges"``: edge1 and edge2 themselves (the crossing's two long edges, like P-MapNet's nuScenes
    ground truth).
``boundary``
    exterior and interior rings of the union of the drivable areas (``make_valid`` first; closed;
    exteriors clockwise, holes counter-clockwise, as HDMapNet orients boundaries).

Lane centre lines: the midpoint of the left and right boundaries after resampling both to the same
number of points (the larger point count, at least one point per metre), in driving direction.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import shapely
import shapely.errors

from ..errors import CityError, ConfigError, HDMapError, first_line
from ..geometry import SegmentIndex, resample_by_count, sample_polylines, to_linestrings
from ..grid import non_negative_float
from .geometry import Box, ccw_ring, clip_lines, clip_typed, outline_rings, union_polygons
from .jsonio import load_json_object
from .model import HDMap, geometry_bounds

REQUIRED_LAYERS = ("lane_segments", "pedestrian_crossings", "drivable_areas")
PED_CROSSING_MODES = ("outline", "edges")
ARCHIVE_GLOB = "log_map_archive_*.json"
#: the archive file name, as the messages spell it
ARCHIVE_NAME = "log_map_archive_<log>____<CITY>_city_<n>.json"
_ARCHIVE_RE = re.compile(r"^log_map_archive_(?P<log>.+)____(?P<city>[A-Za-z]+)_city_(?P<n>\d+)\.json$")

#: spacing (metres) of the points sampled along lines for the duplicate and on-outline tests
SAMPLE_SPACING_M = 1.0
#: default tolerances (metres) of the duplicate-boundary and on-outline tests
DEDUPE_TOL_M = 0.3
BOUNDARY_TOL_M = 0.3


def parse_archive_name(name: str | Path) -> tuple[str, str]:
    """(log id, city code) of an AV2 map archive file name (``log_map_archive_<log>____PIT_city_57819.json``
    -> (``<log>``, ``PIT``)). The city must be an Argoverse 2 city of the registry (:mod:`sdprior.cities`);
    it is returned under its registry name. :class:`HDMapError` otherwise."""
    filename = Path(name).name
    match = _ARCHIVE_RE.match(filename)
    if match is None:
        raise HDMapError(f"{filename}: not an Argoverse 2 map archive name ({ARCHIVE_NAME})")
    return match.group("log"), _av2_city(match.group("city"), filename)


def _av2_city(code: str, filename: str) -> str:
    from ..cities import load_registry  # pyproj: only when an archive is named

    registry = load_registry()
    try:
        city = registry.get(code)
    except CityError:
        city = None
    if city is None or city.dataset != "av2":
        known = ", ".join(c.name for c in registry.cities if c.dataset == "av2")
        raise HDMapError(f"unknown city code {code!r} in {filename}; known Argoverse 2 cities: {known}")
    return city.name


def find_archive(src: str | Path) -> tuple[Path, str]:
    """The map archive of an AV2 log directory (or of its ``map/`` directory, or the archive itself) and
    its city code (:func:`parse_archive_name`). :class:`HDMapError` (one line) when there is none, several
    or a badly named one."""
    src = Path(src)
    if src.is_file():
        return src, parse_archive_name(src.name)[1]
    if not src.is_dir():
        raise HDMapError(f"HD map not found: {src}")
    for folder in (src / "map", src):
        found = sorted(folder.glob(ARCHIVE_GLOB))
        if len(found) == 1:
            return found[0], parse_archive_name(found[0].name)[1]
        if len(found) > 1:
            names = ", ".join(p.name for p in found)
            raise HDMapError(f"{folder}: several map archives ({len(found)}: {names}); keep or pass the one to use")
    raise HDMapError(f"{src}: no map archive map/{ARCHIVE_NAME} (not an Argoverse 2 log directory?)")


class AV2MapOptions(TypedDict, total=False):
    """The Argoverse 2 divider options of :func:`read_av2_map`, also taken by :func:`sdprior.hdmap.load_hdmap`:
    ``include_unmarked`` [False], ``dedupe_tol_m`` [:data:`DEDUPE_TOL_M`], ``boundary_tol_m``
    [:data:`BOUNDARY_TOL_M`] (metres)."""

    include_unmarked: bool
    dedupe_tol_m: float
    boundary_tol_m: float


def read_av2_map(
    src: str | Path,
    box: Box | None = None,
    ped_crossing_mode: str = "outline",
    include_unmarked: bool = False,
    dedupe_tol_m: float = DEDUPE_TOL_M,
    boundary_tol_m: float = BOUNDARY_TOL_M,
) -> HDMap:
    """Read an Argoverse 2 log map (log directory or archive JSON) into an :class:`HDMap` (city frame)."""
    if ped_crossing_mode not in PED_CROSSING_MODES:
        raise ConfigError(
            f"ped_crossing_mode: unknown mode {ped_crossing_mode!r}; use one of: {', '.join(PED_CROSSING_MODES)}"
        )
    dedupe_tol_m = non_negative_float("dedupe_tol_m", dedupe_tol_m)
    boundary_tol_m = non_negative_float("boundary_tol_m", boundary_tol_m)
    path, city = find_archive(src)
    data = load_json_object(path)
    present = [name for name in REQUIRED_LAYERS if isinstance(data.get(name), (dict, list))]
    if not present:
        raise HDMapError(f"{path.name}: not an HD map (no Argoverse 2 map layers {', '.join(REQUIRED_LAYERS)})")
    missing = [name for name in REQUIRED_LAYERS if name not in present]
    if missing:
        raise HDMapError(f"{path.name}: missing map layer(s) {', '.join(missing)} (not an Argoverse 2 map archive?)")
    lanes = _records(data["lane_segments"])
    crossings = _records(data["pedestrian_crossings"])
    areas = _records(data["drivable_areas"])

    try:
        area_polys = [shapely.Polygon(pts) for pts in (_xy(a["area_boundary"]) for a in areas) if len(pts) >= 3]
        drivable = union_polygons(area_polys)

        bounds_lines, bound_marks, centerlines, lane_types = [], [], [], []
        for lane in lanes:
            left, right = _xy(lane["left_lane_boundary"]), _xy(lane["right_lane_boundary"])
            for line, mark in ((left, lane.get("left_lane_mark_type")), (right, lane.get("right_lane_mark_type"))):
                if len(line) >= 2 and (include_unmarked or mark != "NONE"):
                    bounds_lines.append(line)
                    bound_marks.append(mark)
            if len(left) >= 2 and len(right) >= 2:
                centerlines.append(lane_centerline(left, right))
                lane_types.append(lane.get("lane_type"))

        if ped_crossing_mode == "outline":
            ped = [ccw_ring(np.concatenate([_xy(c["edge1"]), _xy(c["edge2"])[::-1]])) for c in crossings]
        else:
            ped = [edge for c in crossings for edge in (_xy(c["edge1"]), _xy(c["edge2"]))]
    except (KeyError, TypeError, AttributeError, ValueError, shapely.errors.ShapelyError) as exc:
        raise HDMapError(f"{path.name}: malformed map record ({type(exc).__name__}: {first_line(exc)})") from None

    rings = outline_rings(drivable)
    keep = _unique_lines(bounds_lines, dedupe_tol_m)
    keep &= ~_on_lines(bounds_lines, rings, boundary_tol_m)
    divider = [line for line, k in zip(bounds_lines, keep) if k]
    divider_types = [m for m, k in zip(bound_marks, keep) if k]
    ped = [p for p in ped if len(p) >= 2]

    if box is not None:
        divider, divider_types = clip_typed(divider, divider_types, box)
        centerlines, lane_types = clip_typed(centerlines, lane_types, box)
        ped = clip_lines(ped, box)
        rings = clip_lines(rings, box)
    class_lines = {"divider": divider, "ped_crossing": ped, "boundary": rings}
    return HDMap(
        class_lines=class_lines,
        lane_centerlines=centerlines,
        bounds=box if box is not None else geometry_bounds(*class_lines.values(), centerlines),
        city=city,
        source=path,
        dataset="av2",
        lane_types=lane_types,
        divider_types=divider_types,
        drivable_area=drivable,
    )


def lane_centerline(left: np.ndarray, right: np.ndarray, spacing_m: float = SAMPLE_SPACING_M) -> np.ndarray:
    """Midpoints of ``left`` and ``right`` resampled to one common point count (>= one per ``spacing_m``)."""
    length = max(_length(left), _length(right))
    count = max(len(left), len(right), int(math.ceil(length / spacing_m)) + 1, 2)
    return 0.5 * (resample_by_count(left, count) + resample_by_count(right, count))


def _records(layer: Mapping[str, Any] | Sequence[Any]) -> list[dict[str, Any]]:
    values = list(layer.values()) if isinstance(layer, Mapping) else list(layer)
    return [v for v in values if isinstance(v, dict)]


def _xy(points: Sequence[Mapping[str, Any]]) -> np.ndarray:
    return np.array([(float(p["x"]), float(p["y"])) for p in points], dtype=np.float64).reshape(-1, 2)


def _length(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def _line_samples(lines: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Points every :data:`SAMPLE_SPACING_M` along each line (ends included; a zero-length line: its
    first point), as shapely Points, and the line each lies on (sorted)."""
    pts, owner = sample_polylines(lines, SAMPLE_SPACING_M)
    sampled = np.zeros(len(lines), dtype=bool)
    sampled[owner] = True
    lone = np.flatnonzero(~sampled)
    if lone.size:
        pts = np.concatenate([pts, np.array([np.asarray(lines[int(i)], dtype=np.float64)[0, :2] for i in lone])])
        owner = np.concatenate([owner, lone])
        order = np.argsort(owner, kind="stable")
        pts, owner = pts[order], owner[order]
    return shapely.points(pts), owner


def _unique_lines(lines: list[np.ndarray], tol_m: float, covered: float = 0.9) -> np.ndarray:
    """Mask of lines to keep: a line mostly (``covered`` of its samples) within ``tol_m`` of kept ones is
    dropped. Lines are visited longest first; candidates come from one segment index of all lines."""
    keep = np.zeros(len(lines), dtype=bool)
    if not lines:
        return keep
    geoms = to_linestrings(lines)
    index = SegmentIndex.build(lines, max_piece_m=None)
    samples, owner = _line_samples(lines)
    first = np.searchsorted(owner, np.arange(len(lines) + 1))
    boxes = shapely.bounds(geoms) + np.array([-tol_m, -tol_m, tol_m, tol_m])
    for i in np.argsort(-shapely.length(geoms), kind="stable"):
        _, pieces = index.query(boxes[i : i + 1])
        near = np.unique(index.line[pieces])
        near = near[keep[near]]
        if near.size:
            pts = samples[first[i] : first[i + 1]]
            d = shapely.distance(pts[:, None], geoms[near][None, :]).min(axis=1)
            if np.mean(d <= tol_m) >= covered:
                continue
        keep[i] = True
    return keep


def _on_lines(lines: list[np.ndarray], reference: list[np.ndarray], tol_m: float, share: float = 0.5) -> np.ndarray:
    """Mask of lines with at least ``share`` of their samples within ``tol_m`` of ``reference`` lines."""
    if not lines or not reference:
        return np.zeros(len(lines), dtype=bool)
    ref = shapely.multilinestrings(to_linestrings(reference))
    shapely.prepare(ref)
    samples, owner = _line_samples(lines)
    near = np.bincount(owner, weights=shapely.dwithin(samples, ref, tol_m), minlength=len(lines))
    return near / np.bincount(owner, minlength=len(lines)) >= share
