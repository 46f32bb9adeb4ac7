"""The HD-map ground truth every reader returns: class polylines and lane centre lines, city frame.

Coordinates are city-frame metres (x east, y north) as float64 ``(K, 2)`` arrays. Closed outlines
(boundaries, pedestrian-crossing outlines) repeat their first point at the end, so a consumer can
draw every entry as an open polyline.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry.base import BaseGeometry

from ..classes import CLASSES
from ..errors import ConfigError
from .geometry import Box


@dataclass(frozen=True, eq=False)
class HDMap:
    """HD-map ground truth of one map (a nuScenes map, an Argoverse 2 log map), city frame. A value:
    frozen, compared and hashed by identity (so it can key a ``weakref.WeakKeyDictionary`` cache).

    ``class_lines`` maps each name of :data:`~sdprior.classes.CLASSES` (in that order; a missing class
    is empty) to a tuple of ``(K, 2)`` float64 polylines. ``lane_centerlines`` are the lanes' centre
    lines in driving direction, with ``lane_types`` (dataset lane type, e.g. ``VEHICLE``/``BIKE``/
    ``BUS`` or ``CAR``; ``None`` when unknown) per line; ``divider_types`` gives the mark type of each
    divider. ``drivable_area`` is the (valid) union polygon the boundaries outline, or ``None``.
    ``bounds`` is (xmin, ymin, xmax, ymax): the query box when the map was read for one, else the
    extent of the geometry. Sequences given as lists are stored as tuples.
    """

    class_lines: Mapping[str, Sequence[np.ndarray]]
    lane_centerlines: Sequence[np.ndarray]
    bounds: Box
    city: str | None = None
    source: Path | None = None
    dataset: str | None = None
    lane_types: Sequence[str | None] = ()
    divider_types: Sequence[str | None] = ()
    drivable_area: BaseGeometry | None = None

    def __post_init__(self) -> None:
        # the classes first, in CLASSES order, then any extra ones
        ordered = {name: tuple(self.class_lines.get(name, ())) for name in CLASSES}
        ordered.update({k: tuple(v) for k, v in self.class_lines.items() if k not in ordered})
        lanes = tuple(self.lane_centerlines)
        lane_types = tuple(self.lane_types) or (None,) * len(lanes)
        divider_types = tuple(self.divider_types) or (None,) * len(ordered["divider"])
        if len(lane_types) != len(lanes):
            raise ConfigError(f"lane_types: {len(lane_types)} lane types for {len(lanes)} lane centre lines")
        if len(divider_types) != len(ordered["divider"]):
            raise ConfigError(
                f"divider_types: {len(divider_types)} divider types for {len(ordered['divider'])} dividers"
            )
        if len(self.bounds) != 4:
            raise ConfigError(f"bounds must be (xmin, ymin, xmax, ymax); got {self.bounds!r}")
        for name, value in (
            ("class_lines", ordered),
            ("lane_centerlines", lanes),
            ("lane_types", lane_types),
            ("divider_types", divider_types),
            ("bounds", tuple(float(v) for v in self.bounds)),
            ("source", None if self.source is None else Path(self.source)),
        ):
            object.__setattr__(self, name, value)

    def summary(self) -> dict[str, Any]:
        """Counts and lengths (metres) per class, for reports and ``--json`` output."""

        def total(lines: Sequence[np.ndarray]) -> float:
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


def geometry_bounds(*groups: Sequence[np.ndarray]) -> Box:
    """(xmin, ymin, xmax, ymax) of every polyline in ``groups``; zeros when there is none."""
    arrays = [line for group in groups for line in group if len(line)]
    if not arrays:
        return (0.0, 0.0, 0.0, 0.0)
    pts = np.concatenate(arrays)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
