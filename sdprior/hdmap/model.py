"""The HD-map ground truth every reader returns: class polylines and lane centre lines, city frame.

Coordinates are city-frame metres (x east, y north) as float64 ``(K, 2)`` arrays. Closed outlines
(boundaries, pedestrian-crossing outlines) repeat their first point at the end, so a consumer can
draw every entry as an open polyline.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import HDMapError

#: HD-map classes in raster channel order (HDMapNet / P-MapNet).
CLASSES = ("divider", "ped_crossing", "boundary")

Bounds = tuple[float, float, float, float]


@dataclass
class HDMap:
    """HD-map ground truth of one map (a nuScenes map, an Argoverse 2 log map), city frame.

    ``class_lines`` maps each name of :data:`CLASSES` (in that order) to a list of ``(K, 2)`` float64
    polylines. ``lane_centerlines`` are the lanes' centre lines in driving direction, with
    ``lane_types`` (dataset lane type, e.g. ``VEHICLE``/``BIKE``/``BUS`` or ``CAR``) per line.
    ``drivable_area`` is the (valid) union polygon the boundaries outline, or ``None``.
    ``bounds`` is (xmin, ymin, xmax, ymax): the query box when the map was read for one, else the
    extent of the geometry.
    """

    class_lines: dict[str, list[np.ndarray]]
    lane_centerlines: list[np.ndarray]
    bounds: Bounds
    city: str | None = None
    source: Path | None = None
    dataset: str | None = None
    lane_types: list[str | None] = field(default_factory=list)
    divider_types: list[str | None] = field(default_factory=list)
    drivable_area: Any = None

    def __post_init__(self) -> None:
        # the classes first, in CLASSES order (a missing class is empty), then any extra ones
        ordered = {name: list(self.class_lines.get(name, [])) for name in CLASSES}
        ordered.update({k: v for k, v in self.class_lines.items() if k not in ordered})
        self.class_lines = ordered
        self.lane_types = list(self.lane_types) or [None] * len(self.lane_centerlines)
        self.divider_types = list(self.divider_types) or [None] * len(self.class_lines["divider"])
        if len(self.lane_types) != len(self.lane_centerlines):
            raise HDMapError(f"{len(self.lane_types)} lane types for {len(self.lane_centerlines)} lane centre lines")
        if len(self.divider_types) != len(self.class_lines["divider"]):
            raise HDMapError(f"{len(self.divider_types)} divider types for {len(self.class_lines['divider'])} dividers")

    def summary(self) -> dict[str, Any]:
        """Counts and lengths (metres) per class, for reports and ``--json`` output."""

        def total(lines: list[np.ndarray]) -> float:
            return float(sum(np.linalg.norm(np.diff(line, axis=0), axis=1).sum() for line in lines))

        return {
            "source": str(self.source) if self.source else None,
            "dataset": self.dataset,
            "city": self.city,
            "bounds": [round(v, 3) for v in self.bounds],
            "classes": {
                name: {"count": len(lines), "length_m": round(total(lines), 1)}
                for name, lines in self.class_lines.items()
            },
            "lane_centerlines": {
                "count": len(self.lane_centerlines),
                "length_m": round(total(self.lane_centerlines), 1),
            },
        }


def geometry_bounds(*groups: list[np.ndarray]) -> Bounds:
    """(xmin, ymin, xmax, ymax) of every polyline in ``groups``; zeros when there is none."""
    arrays = [line for group in groups for line in group if len(line)]
    if not arrays:
        return (0.0, 0.0, 0.0, 0.0)
    pts = np.concatenate(arrays)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
