"""nuScenes map expansion reader (``<dataroot>/maps/expansion/<map>.json``, version >= 1.3;
:func:`map_expansion_path` gives a location's file).

The file is one JSON object of layers (lists of records keyed by ``token``). Geometric layers:
``node`` {token, x, y}; ``line`` {token, node_tokens}; ``polygon`` {token, exterior_node_tokens,
holes: [{node_tokens}]}. Semantic layers used here: ``road_segment`` and ``lane`` (``polygon_token``),
``ped_crossing`` (``polygon_token``), ``road_divider`` and ``lane_divider`` (``line_token``), and the
optional ``arcline_path_3`` (lane token -> list of arc-line paths) for lane centre lines. Other
layers and unknown keys are ignored. Coordinates are already city-frame metres (x east, y north).

Classes, as HDMapNet / P-MapNet build their ground truth:

``divider``
    every ``road_divider`` and ``lane_divider`` line, in its stored direction.
``ped_crossing``
    ``ped_crossing_mode="outline"`` (default): closed exterior outlines, counter-clockwise, of the
    union of the crossing polygons (HDMapNet unions overlapping crossings and orients them so).
    ``"edges"``: the two longest edges of each crossing polygon's exterior, as P-MapNet's nuScenes
    ground truth uses.
``boundary``
    exterior (clockwise) and interior (counter-clockwise) rings of ``union_all(road_segment ∪ lane)``
    after ``make_valid``, closed — HDMapNet's orientation.

HDMapNet/P-MapNet build these per ego patch: they cut the polygons to the patch, take the outline of
the union and intersect it with the patch shrunk by 0.2 m, so that the patch edge never becomes a
boundary. Here the outline is taken once for the whole map (city frame) and the rasteriser cuts it
per patch, which gives the same lines inside each patch without re-doing the union per sample.

Lane centre lines come from ``arcline_path_3`` (the devkit's arc-line paths, discretised every
0.5 m here) for ``lane`` and ``lane_connector`` records (type ``CONNECTOR`` for the latter); lanes
without paths have no centre line (HDMapNet does not use them). Polygons with holes or
self-intersections are repaired with ``make_valid``; degenerate rings (< 3 nodes) are skipped. With
``box`` only records intersecting it are kept and lines are cut to it (rings become open where the
box cuts them; the box edge never becomes a boundary).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import shapely
import shapely.errors

from ..errors import ConfigError, DatasetError, HDMapError, first_line
from .geometry import (
    Box,
    clip_lines,
    clip_typed,
    exterior_rings,
    longest_edges,
    outline_rings,
    polygonal_parts,
    union_polygons,
)
from .jsonio import load_json_object
from .model import HDMap, geometry_bounds

#: where a nuScenes dataroot keeps the map-expansion files (one ``<location>.json`` per map)
EXPANSION_DIR = Path("maps", "expansion")
MIN_VERSION = (1, 3)
REQUIRED_LAYERS = ("node", "line", "polygon", "road_segment", "lane", "ped_crossing", "road_divider", "lane_divider")
PED_CROSSING_MODES = ("outline", "edges")

#: spacing (metres) at which arc-line paths are discretised into centre-line points
ARCLINE_RESOLUTION_M = 0.5


def map_expansion_dir(dataroot: str | Path) -> Path:
    """The folder of a nuScenes dataroot's map-expansion files: ``<dataroot>/maps/expansion`` (not checked)."""
    return Path(dataroot) / EXPANSION_DIR


def map_expansion_path(dataroot: str | Path, location: str) -> Path:
    """The nuScenes map-expansion JSON of ``location`` (e.g. ``boston-seaport``):
    ``<dataroot>/maps/expansion/<location>.json``. :class:`DatasetError` (one line, naming the maps
    present) when the file is missing."""
    folder = map_expansion_dir(dataroot)
    path = folder / f"{location}.json"
    if path.is_file():
        return path
    if folder.is_dir():
        names = ", ".join(sorted(p.stem for p in folder.glob("*.json"))) or "none"
        hint = f"maps there: {names}"
    else:
        hint = f"{folder} does not exist: unpack the nuScenes map expansion v1.3 into {Path(dataroot) / 'maps'}"
    raise DatasetError(f"nuScenes map expansion of {location!r} not found: {path} ({hint})")


def read_nuscenes_map(path: str | Path, box: Box | None = None, ped_crossing_mode: str = "outline") -> HDMap:
    """Read a nuScenes map expansion JSON file into an :class:`HDMap` (city frame)."""
    path = Path(path)
    if ped_crossing_mode not in PED_CROSSING_MODES:
        raise ConfigError(
            f"ped_crossing_mode: unknown mode {ped_crossing_mode!r}; use one of: {', '.join(PED_CROSSING_MODES)}"
        )
    data = load_json_object(path)
    _check_kind_and_version(data, path)
    missing = [name for name in REQUIRED_LAYERS if not isinstance(data.get(name), list)]
    if missing:
        raise HDMapError(f"{path.name}: missing map layer(s) {', '.join(missing)} (not a nuScenes map expansion file?)")
    try:
        return _build(data, path, box, ped_crossing_mode)
    except (KeyError, TypeError, AttributeError, ValueError, shapely.errors.ShapelyError) as exc:
        raise HDMapError(f"{path.name}: malformed map record ({type(exc).__name__}: {first_line(exc)})") from None


def _build(data: dict[str, Any], path: Path, box: Box | None, ped_crossing_mode: str) -> HDMap:
    nodes = _NodeTable(data["node"], path)
    lines = {rec["token"]: rec.get("node_tokens", []) for rec in data["line"] if "token" in rec}
    polygons = {rec["token"]: rec for rec in data["polygon"] if "token" in rec}
    box_geom = shapely.box(*box) if box is not None else None

    def polygon_of(token: str, layer: str) -> shapely.Polygon | None:
        rec = polygons.get(token)
        if rec is None:
            raise HDMapError(f"{path.name}: {layer} refers to unknown polygon {token!r}")
        exterior = nodes.coords(rec.get("exterior_node_tokens", []), layer)
        if len(exterior) < 3:
            return None
        holes = [nodes.coords(h.get("node_tokens", []), layer) for h in rec.get("holes", []) or []]
        return shapely.Polygon(exterior, [h for h in holes if len(h) >= 3])

    def layer_polygons(layer: str) -> list[shapely.Polygon]:
        geoms = [polygon_of(rec["polygon_token"], layer) for rec in data[layer] if rec.get("polygon_token")]
        geoms = [g for g in geoms if g is not None]
        if box_geom is not None and geoms:
            arr = np.asarray(geoms, dtype=object)
            geoms = list(arr[shapely.intersects(arr, box_geom)])
        return geoms

    def layer_lines(layer: str) -> list[np.ndarray]:
        out = []
        for rec in data[layer]:
            token = rec.get("line_token")
            if token not in lines:
                raise HDMapError(f"{path.name}: {layer} refers to unknown line {token!r}")
            coords = nodes.coords(lines[token], layer)
            if len(coords) >= 2:
                out.append(coords)
        return out

    road_polygons = layer_polygons("road_segment") + layer_polygons("lane")
    drivable = union_polygons(road_polygons)
    boundary = clip_lines(outline_rings(drivable), box)
    divider = clip_lines(layer_lines("road_divider") + layer_lines("lane_divider"), box)

    crossings = layer_polygons("ped_crossing")
    if ped_crossing_mode == "outline":
        ped = exterior_rings(union_polygons(crossings))
    else:
        ped = [edge for poly in polygonal_parts(crossings) for edge in longest_edges(poly)]
    ped = clip_lines(ped, box)

    centerlines, lane_types = _lane_centerlines(data, path)
    centerlines, lane_types = clip_typed(centerlines, lane_types, box)

    class_lines = {"divider": divider, "ped_crossing": ped, "boundary": boundary}
    return HDMap(
        class_lines=class_lines,
        lane_centerlines=centerlines,
        bounds=box if box is not None else geometry_bounds(*class_lines.values(), centerlines),
        city=path.stem,
        source=path,
        dataset="nuscenes",
        lane_types=lane_types,
        drivable_area=drivable,
    )


def _check_kind_and_version(data: dict[str, Any], path: Path) -> None:
    """Refuse an AV2 archive, a JSON that is no HD map at all, and map versions before 1.3."""
    if "lane_segments" in data and "node" not in data:
        raise HDMapError(
            f"{path.name} looks like an Argoverse 2 map archive, not a nuScenes map expansion; name it "
            "log_map_archive_*.json or pass its log directory"
        )
    if not any(name in data for name in REQUIRED_LAYERS):
        raise HDMapError(
            f"{path.name}: not an HD map (none of the nuScenes map-expansion layers {', '.join(REQUIRED_LAYERS)})"
        )
    raw = data.get("version", "1.0")  # the devkit treats a file without a version as 1.0
    try:
        version = tuple(int(part) for part in str(raw).split("."))
    except ValueError:
        raise HDMapError(f"{path.name}: unknown map version {raw!r} (expected e.g. '1.3')") from None
    if version < MIN_VERSION:
        raise HDMapError(
            f"{path.name}: map version {raw} is too old; sdprior needs nuScenes map expansion v1.3 or later "
            "(download it from nuscenes.org)"
        )


class _NodeTable:
    """Node token -> (x, y) lookup, vectorised per token list."""

    def __init__(self, records: list[dict[str, Any]], path: Path) -> None:
        self.path = path
        try:
            self.index = {rec["token"]: i for i, rec in enumerate(records)}
            self.xy = np.array([(float(rec["x"]), float(rec["y"])) for rec in records], dtype=np.float64).reshape(-1, 2)
        except (KeyError, TypeError, ValueError):
            raise HDMapError(f"{path.name}: malformed 'node' records (each needs token, x, y)") from None

    def coords(self, tokens: list[str], layer: str) -> np.ndarray:
        try:
            idx = [self.index[t] for t in tokens]
        except KeyError as exc:
            raise HDMapError(f"{self.path.name}: {layer} refers to unknown node {exc.args[0]!r}") from None
        return self.xy[idx]


def _lane_centerlines(data: dict[str, Any], path: Path) -> tuple[list[np.ndarray], list[str | None]]:
    arclines = data.get("arcline_path_3")
    if not isinstance(arclines, dict):
        return [], []
    # lane connectors (inside intersections) have no lane_type of their own
    records = [(rec, rec.get("lane_type")) for rec in data.get("lane", [])]
    records += [(rec, "CONNECTOR") for rec in data.get("lane_connector") or []]
    lines: list[np.ndarray] = []
    types: list[str | None] = []
    for rec, kind in records:
        paths = arclines.get(rec.get("token"))
        if not paths:
            continue
        try:
            pts = np.concatenate([discretize_arcline(p, ARCLINE_RESOLUTION_M) for p in paths])
        except (KeyError, TypeError, ValueError, IndexError):
            raise HDMapError(f"{path.name}: malformed arcline_path_3 entry for lane {rec.get('token')!r}") from None
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        pts = pts[keep]
        if len(pts) >= 2:
            lines.append(pts)
            types.append(kind)
    return lines, types


_SIGN = {"L": 1.0, "R": -1.0, "S": 0.0}


class ArclinePath(TypedDict):
    """One ``arcline_path_3`` entry of the nuScenes map expansion."""

    start_pose: Sequence[float]
    shape: str
    radius: float
    segment_length: Sequence[float]


def discretize_arcline(path: ArclinePath, resolution_m: float = ARCLINE_RESOLUTION_M) -> np.ndarray:
    """(x, y) points along a nuScenes arc-line path, about every ``resolution_m`` metres (ends included).

    A path is ``start_pose`` (x, y, yaw in radians), ``shape`` (three letters L/S/R: turn left, go
    straight, turn right), ``radius`` (metres) and ``segment_length`` (three lengths, metres). Written
    here (vectorised with numpy) because the devkit's version is a per-point Python loop and pulls in
    the whole devkit.
    """
    x, y, yaw = (float(v) for v in path["start_pose"][:3])
    radius = float(path["radius"])
    lengths = [float(v) for v in path["segment_length"]]
    signs = [_SIGN[c] for c in str(path["shape"])]
    total = sum(lengths)
    count = max(int(math.ceil(total / resolution_m)) + 1, 2)
    s_all = np.linspace(0.0, total, count)
    out = np.empty((count, 2))
    start = 0.0
    for i, (length, sign) in enumerate(zip(lengths, signs)):
        last = i == len(lengths) - 1
        sel = (s_all >= start) & ((s_all <= start + length) if last else (s_all < start + length))
        s = s_all[sel] - start
        if sign == 0.0 or radius <= 0:
            out[sel, 0] = x + s * math.cos(yaw)
            out[sel, 1] = y + s * math.sin(yaw)
            x, y = x + length * math.cos(yaw), y + length * math.sin(yaw)
        else:
            k = sign / radius
            out[sel, 0] = x + (np.sin(yaw + k * s) - math.sin(yaw)) / k
            out[sel, 1] = y - (np.cos(yaw + k * s) - math.cos(yaw)) / k
            x, y = (
                x + (math.sin(yaw + k * length) - math.sin(yaw)) / k,
                y - (math.cos(yaw + k * length) - math.cos(yaw)) / k,
            )
            yaw += k * length
        start += length
    return out
