"""P-MapNet's SD raster path, re-implemented from its description (REFERENCE.md §6) as a baseline.

Per sample: shapely ``intersection`` of EVERY city line with the rotated patch polygon (no spatial
index), affine transform of the clipped geometry to the patch (rotate by -yaw about the patch centre,
translate the patch corner to the origin, scale to pixels), resample each clipped line to 50 evenly
spaced points, truncate the pixel coordinates to integers and draw them with ``cv2.polylines``
(thickness 5, integer coordinates). P-MapNet's raster is 1 on roads and -1 elsewhere; this one is 1/0 on
the same (H, W) layout as sdprior's so the two can be compared pixel for pixel.

Resampling: ``resample="loop"`` calls ``line.interpolate(d)`` once per point in a Python loop, as the
published HDMapNet/P-MapNet code does; ``resample="vectorised"`` uses shapely 2's
``line_interpolate_point`` for all 50 points at once (an optimised variant, faster than the original,
which makes a speed comparison against it conservative). Both give the same raster.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import shapely
from shapely import affinity

from sdprior.settings import DEFAULT_RANGE_M, DEFAULT_RESOLUTION_M, DEFAULT_THICKNESS_PX

RESAMPLE_POINTS = 50


def pmapnet_patch_raster(
    lines: Sequence[shapely.LineString],
    pose: Sequence[float],
    range_m: Sequence[float] = DEFAULT_RANGE_M,
    resolution: float = DEFAULT_RESOLUTION_M,
    thickness: int = DEFAULT_THICKNESS_PX,
    resample: str = "loop",
) -> np.ndarray:
    """(H, W) uint8 0/1 raster of ``lines`` (city-frame shapely LineStrings) for one pose (x, y, yaw_deg)."""
    x, y, yaw = (float(v) for v in pose)
    range_x, range_y = (float(v) for v in range_m)
    height, width = int(round(range_y / resolution)), int(round(range_x / resolution))
    patch = affinity.rotate(
        shapely.box(x - range_x / 2, y - range_y / 2, x + range_x / 2, y + range_y / 2), yaw, origin=(x, y)
    )
    canvas = np.zeros((height, width), dtype=np.uint8)
    for line in lines:  # every city line, as P-MapNet does
        clipped = line.intersection(patch)
        if clipped.is_empty:
            continue
        clipped = affinity.rotate(clipped, -yaw, origin=(x, y))
        clipped = affinity.affine_transform(clipped, [1.0, 0.0, 0.0, 1.0, -x + range_x / 2, -y + range_y / 2])
        clipped = affinity.scale(clipped, xfact=1 / resolution, yfact=1 / resolution, origin=(0, 0))
        for part in shapely.get_parts(clipped):
            if part.geom_type != "LineString" or part.length == 0:
                continue
            distances = np.linspace(0, part.length, RESAMPLE_POINTS)
            if resample == "loop":
                points = np.array([part.interpolate(d).coords[0] for d in distances])
            else:
                points = shapely.get_coordinates(shapely.line_interpolate_point(part, distances))
            cv2.polylines(canvas, [points.astype(np.int32)], False, 1, thickness)
    return canvas


def pmapnet_rasterize(
    lines: Sequence[shapely.LineString],
    poses: np.ndarray,
    range_m: Sequence[float] = DEFAULT_RANGE_M,
    resolution: float = DEFAULT_RESOLUTION_M,
    thickness: int = DEFAULT_THICKNESS_PX,
    resample: str = "loop",
) -> np.ndarray:
    """(N, 1, H, W) uint8 0/1 rasters of ``poses`` (N, 3), one :func:`pmapnet_patch_raster` per pose."""
    rasters = [
        pmapnet_patch_raster(lines, pose, range_m, resolution, thickness, resample) for pose in np.atleast_2d(poses)
    ]
    return np.stack(rasters)[:, None]


def agreement_within_1px(ours: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(fraction of ``ours``' lit pixels within 1 px of a lit ``reference`` pixel, and the converse).

    "Within 1 px" = inside the 3×3 dilation of the other raster. Arrays (..., H, W), pooled over samples;
    a side with no lit pixel scores 1.0.
    """
    ours = ours.reshape(-1, *ours.shape[-2:]) > 0
    reference = reference.reshape(-1, *reference.shape[-2:]) > 0
    kernel = np.ones((3, 3), np.uint8)
    hit_ours = hit_ref = lit_ours = lit_ref = 0
    for a, b in zip(ours, reference):
        grown_a = cv2.dilate(a.astype(np.uint8), kernel) > 0
        grown_b = cv2.dilate(b.astype(np.uint8), kernel) > 0
        hit_ours += int((a & grown_b).sum())
        hit_ref += int((b & grown_a).sum())
        lit_ours += int(a.sum())
        lit_ref += int(b.sum())
    return (hit_ours / lit_ours if lit_ours else 1.0, hit_ref / lit_ref if lit_ref else 1.0)
