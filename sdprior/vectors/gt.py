"""Ground-truth vectors of ego poses from an HD map's own polylines (not traced from a raster).

Each map polyline of a class (:attr:`sdprior.hdmap.HDMap.class_lines`; closed outlines are closed lines) is
moved into the ego frame of each pose whose patch it reaches and cut to the patch box, as MapTR's and
P-MapNet's ground truth is (``line.intersection(patch)``); every part of a cut line is one element, but
for the two parts of a closed outline that the cut also splits at its first vertex, which are joined
(their ``ops.linemerge``). Rows
come pose by pose, then class by class (:data:`~sdprior.classes.CLASSES` order), then in map order.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import shapely

from ..classes import CLASSES
from ..errors import CacheError, ConfigError, HDMapError
from ..grid import EgoGrid
from ..poses.check import as_poses
from .io import Element, vectors_frame

if TYPE_CHECKING:
    import geopandas as gpd

_LINE_TYPES = (1, 2)  # LineString, LinearRing


def patch_box(grid: EgoGrid) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of the ego patch, metres: x forward in [-X/2, X/2], y left in [-Y/2, Y/2]."""
    hx, hy = 0.5 * grid.range_x, 0.5 * grid.range_y
    return (-hx, -hy, hx, hy)


def _map_lines(hdmap: object) -> tuple[list[np.ndarray], np.ndarray]:
    """Every polyline of the map's classes (city frame) and its class index, class by class."""
    class_lines = getattr(hdmap, "class_lines", None)
    if not isinstance(class_lines, Mapping):
        raise HDMapError("the HD map has no class_lines dict (divider, ped_crossing, boundary -> polylines)")
    lines: list[np.ndarray] = []
    labels: list[int] = []
    for label, name in enumerate(CLASSES):
        for polyline in class_lines.get(name, ()):
            array = np.asarray(polyline, dtype=np.float64)
            if array.ndim != 2 or array.shape[1] < 2:
                raise HDMapError(f"HD map {name} polylines must be (K, 2) arrays; got shape {array.shape}")
            if len(array) >= 2:
                lines.append(array[:, :2])
                labels.append(label)
    return lines, np.asarray(labels, dtype=np.int64)


def clipped_ego_lines(hdmap: object, poses: npt.ArrayLike, grid: EgoGrid) -> list[list[tuple[int, np.ndarray]]]:
    """Per pose, its (class index, (K, 2) ego points) elements: the map's lines cut to the patch.

    One spatial-index query for all poses, one vectorised transform and one vectorised intersection
    with the patch box for all (pose, line) pairs.
    """
    poses = as_poses(poses)
    out: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(len(poses))]
    lines, labels = _map_lines(hdmap)
    if not lines or not len(poses):
        return out
    tree = shapely.STRtree(
        shapely.linestrings(np.concatenate(lines), indices=np.repeat(np.arange(len(lines)), [len(a) for a in lines]))
    )
    box = patch_box(grid)
    corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]])
    yaw = np.radians(poses[:, 2])
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    cx = poses[:, :1] + c * corners[:, 0] - s * corners[:, 1]
    cy = poses[:, 1:2] + s * corners[:, 0] + c * corners[:, 1]
    patches = shapely.polygons(np.stack((cx, cy), axis=-1))
    pose_idx, line_idx = tree.query(patches, predicate="intersects")
    if not len(pose_idx):
        return out
    order = np.lexsort((line_idx, pose_idx))  # pose, then line (class by class, map order)
    pose_idx, line_idx = pose_idx[order], line_idx[order]
    sizes = np.asarray([len(a) for a in lines])
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    all_coords = np.concatenate(lines)
    counts = sizes[line_idx]
    pair = np.repeat(np.arange(len(line_idx)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    pts = all_coords[starts[line_idx][pair] + offsets]
    p = poses[pose_idx][pair]
    cos, sin = np.cos(np.radians(p[:, 2])), np.sin(np.radians(p[:, 2]))
    dx, dy = pts[:, 0] - p[:, 0], pts[:, 1] - p[:, 1]
    ego = np.column_stack((cos * dx + sin * dy, -sin * dx + cos * dy))
    clipped = shapely.intersection(shapely.linestrings(ego, indices=pair), shapely.box(*box))
    # A closed outline (a boundary or crossing ring) that leaves the patch is cut at the patch edge AND at
    # its first vertex (where the ring starts and ends): rejoin the parts that meet there, as MapTR's and
    # P-MapNet's GT code does (``ops.linemerge`` of the clipped exterior), one outline at a time.
    closed = np.all(all_coords[starts[line_idx]] == all_coords[starts[line_idx] + sizes[line_idx] - 1], axis=1)
    split = closed & (shapely.get_type_id(clipped) == 5)  # MultiLineString
    clipped[split] = shapely.line_merge(clipped[split])
    parts, owner = shapely.get_parts(clipped, return_index=True)
    parts, inner = shapely.get_parts(parts, return_index=True)  # collections of lines and points
    owner = owner[inner]
    keep = np.isin(shapely.get_type_id(parts), _LINE_TYPES) & ~shapely.is_empty(parts)
    for part, k in zip(parts[keep], owner[keep]):
        coords = shapely.get_coordinates(part)
        if len(coords) >= 2:
            out[int(pose_idx[k])].append((int(labels[line_idx[k]]), coords))
    return out


def gt_vectors(
    hdmap: object,
    poses: npt.ArrayLike,
    sample_ids: Sequence[str],
    grid: EgoGrid,
    *,
    cities: str | Mapping[str, str | None] | None = None,
    city_frame: str | None = None,
    cities_file: str | Path | None = None,
) -> gpd.GeoDataFrame:
    """Ground-truth vector frame (schema :mod:`sdprior.vectors.schema`, no score) of ``poses`` (N, 3: city
    x, y metres, yaw degrees CCW from east) named ``sample_ids``, on the patch of ``grid`` (its range; the
    resolution is not used). ``geometry_city`` holds each element in the city frame; its CRS is that of
    ``cities`` (default: the map's city, ``hdmap.city``) in ``city_frame``. Samples whose patch holds no
    map line are kept (in the file's sample list) with no row.
    """
    poses = as_poses(poses)
    ids = [str(s) for s in sample_ids]
    if len(ids) != len(poses):
        raise ConfigError(f"sample_ids: {len(ids)} ids for {len(poses)} poses")
    if len(set(ids)) != len(ids):
        dup = next(s for s in ids if ids.count(s) > 1)
        raise ConfigError(f"sample_ids must be unique; {dup!r} names several poses")
    elements = clipped_ego_lines(hdmap, poses, grid)
    samples: dict[str, list[Element]] = {sid: list(e) for sid, e in zip(ids, elements)}
    city = cities if cities is not None else getattr(hdmap, "city", None)
    return vectors_frame(
        samples,
        role="gt",
        poses={sid: tuple(p) for sid, p in zip(ids, poses.tolist())},
        cities=city,
        city_frame=city_frame,
        range_m=grid.range_m,
        cities_file=cities_file,
    )


def cache_gt_vectors(cache: Any, grid: EgoGrid | None = None) -> gpd.GeoDataFrame:
    """Ground-truth vectors of every sample of ``cache`` (a :class:`~sdprior.cache.CacheDataset`) that has
    an HD map source (:attr:`CacheDataset.hd_sources`): each map's own polylines cut to ``grid``'s patch
    (default: the cache's), as :func:`gt_vectors` cuts them, in the cache's sample order, with
    ``geometry_city`` from the cache's poses and cities. One-line CacheError for a cache without HD map."""
    from ..hdmap import load_hdmap

    grid = grid if grid is not None else cache.config.spec.grid
    sources = list(cache.hd_sources)
    if not any(sources):
        raise CacheError(
            f"cache {cache.path} has no HD map source (built without --hdmap): it has no ground-truth vectors"
        )
    elements: dict[str, list[Element]] = {}
    for source in sorted({s for s in sources if s is not None}):
        rows = [i for i, s in enumerate(sources) if s == source]
        per_pose = clipped_ego_lines(load_hdmap(source), cache.poses[rows], grid)
        for i, found in zip(rows, per_pose):
            elements[cache.sample_ids[i]] = list(found)
    order = [s for s in cache.sample_ids if s in elements]
    where = {sid: i for i, sid in enumerate(cache.sample_ids)}
    return vectors_frame(
        {s: elements[s] for s in order},
        role="gt",
        poses={s: tuple(float(v) for v in cache.poses[where[s]]) for s in order},
        cities={s: cache.cities[where[s]] or None for s in order},
        range_m=grid.range_m,
    )
