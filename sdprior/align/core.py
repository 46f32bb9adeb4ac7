"""Measure (and optionally correct) how far an SD map's centre lines lie from an HD map, city frame.

SD lines are sampled every ``spacing_m`` inside the HD map's region (:func:`~sdprior.align.geometry.hd_region`:
near the HD lanes and on the drivable area). For each sample the report gives the distance to

* ``lanes`` — the nearest HD lane centre line (carriageway lanes; bike lanes left out). An OSM way
  follows the road's middle, so on a correctly placed two-way road this is about half a lane
  width (≈ 1.7 m), not zero;
* ``road_centre`` — the nearest carriageway centre estimated from the HD lanes
  (:func:`~sdprior.align.geometry.road_centre_lines`), the line an OSM way should follow;

and, in the other direction, ``hd_to_sd`` — from HD lane centre points (every metre) to the nearest
SD line. A fit (translation, rigid or similarity; robust ICP, :mod:`sdprior.align.icp`) moves the SD
points onto the ``reference`` lines (``lanes`` or ``road_centre``) and the same statistics are given
after it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from ..atomicio import check_memory
from ..errors import CityError, ConfigError, EmptyResultError
from ..geometry import sample_polylines
from ..grid import non_negative_float, positive_float, positive_int
from ..hdmap.model import HDMap
from .geometry import carriageway_lanes, hd_region, line_index, road_centre_lines
from .icp import DEFAULT_HUBER_M, DEFAULT_MAX_DISTANCE_M, DEFAULT_TRIM, check_fit_options, fit_icp
from .stats import HISTOGRAM_EDGES_M, distance_stats, grid_stats, histogram, histogram_lines
from .transform import Similarity2D

if TYPE_CHECKING:  # geopandas: only where a store is read or written
    from ..store import SDMap

REFERENCES = ("lanes", "road_centre")

#: defaults of :func:`align`: SD sampling step, growth of the drivable area, reach around the HD lanes
#: (metres), cells per side of the per-region statistics
DEFAULT_SPACING_M = 1.0
DEFAULT_MARGIN_M = 3.0
DEFAULT_REACH_M = 10.0
DEFAULT_GRID_CELLS = 3


@dataclass(frozen=True)
class AlignmentReport:
    """Result of :func:`align`: parameters, statistics before/after and the geometry to draw them."""

    fit: str
    reference: str
    transform: Similarity2D
    settings: dict[str, Any]
    stats: dict[str, dict[str, Any]]
    grid: list[dict[str, Any]]
    histogram: dict[str, list[int]]
    icp: dict[str, Any]
    hdmap: dict[str, Any]
    sdmap: dict[str, Any]
    seconds: float = 0.0
    sd_lines: list[np.ndarray] = field(default_factory=list, repr=False)
    sd_points: np.ndarray = field(default_factory=lambda: np.empty((0, 2)), repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly report (see ``sdprior align --json``)."""
        return {
            "fit": self.fit,
            "reference": self.reference,
            "transform": self.transform.to_dict(),
            "icp": self.icp,
            "stats": self.stats,
            "histogram": {"edges_m": [e if np.isfinite(e) else None for e in HISTOGRAM_EDGES_M], **self.histogram},
            "grid": self.grid,
            "settings": self.settings,
            "hdmap": self.hdmap,
            "sdmap": self.sdmap,
            "seconds": round(self.seconds, 3),
        }

    def format_text(self) -> str:
        """Human-readable report."""
        s = self.settings
        lines = [
            f"SD map : {self.sdmap.get('source') or 'in-memory'} (city {self.sdmap.get('city')}, {self.sdmap['lines']} lines)",
            f"HD map : {self.hdmap.get('source')} ({self.hdmap.get('dataset')}, city {self.hdmap.get('city')}, "
            f"{self.hdmap['lane_centerlines']['count']} lane centre lines)",
            f"region : {self.stats['before']['lanes']['count']} SD points every {s['spacing_m']} m within {s['reach_m']} m "
            f"of an HD lane and {s['margin_m']} m of the drivable area",
            "",
            f"{'distance (m)':<28}{'median':>8}{'p90':>8}{'mean':>8}{'<=1 m':>8}{'<=2 m':>8}",
        ]
        labels = {
            "lanes": "SD -> HD lane centres",
            "road_centre": "SD -> HD road centres",
            "hd_to_sd": "HD lane centres -> SD",
        }
        for phase in [p for p in ("before", "after") if p in self.stats]:
            title = "before" if phase == "before" else f"after {self.fit} fit"
            lines.append(f"  {title}")
            for key, label in labels.items():
                st = self.stats[phase][key]
                if not st["count"]:
                    lines.append(f"    {label:<24}{'-':>8}")
                    continue
                lines.append(
                    f"    {label:<24}{st['median_m']:8.2f}{st['p90_m']:8.2f}{st['mean_m']:8.2f}"
                    f"{100 * st['within_1m']:7.0f}%{100 * st['within_2m']:7.0f}%"
                )
        if self.fit != "none":
            t = self.transform
            lines += [
                "",
                f"fit    : {self.fit}, reference {self.reference}, robust {s['robust']}"
                + (f" (keep {100 * s['trim']:.0f} %)" if s["robust"] == "trimmed" else f" (huber {s['huber_m']} m)")
                + f", {self.icp['iterations']} iterations, {'converged' if self.icp['converged'] else 'NOT converged'}, "
                f"{self.icp['inliers']} inliers",
                f"         tx {t.tx:+.3f} m, ty {t.ty:+.3f} m, rotation {t.rotation_deg:+.4f} deg, scale {t.scale:.6f} "
                f"(about x {t.pivot[0]:.1f}, y {t.pivot[1]:.1f})",
            ]
        lines += [
            "",
            f"histogram of SD -> HD {self.reference.replace('_', ' ')} distances ({' | '.join(self.histogram)})",
        ]
        lines += histogram_lines({k: v for k, v in self.histogram.items()})
        lines += [
            "",
            f"per region (3 x 3 over the HD bounds), SD -> HD {self.reference.replace('_', ' ')}: median / p90 m",
        ]
        for cell in self.grid:
            txt = f"    row {cell['row']} col {cell['col']}  n {cell['count']:5d}  before {cell['before_median_m']:5.2f} / {cell['before_p90_m']:5.2f}"
            if "after_median_m" in cell:
                txt += f"   after {cell['after_median_m']:5.2f} / {cell['after_p90_m']:5.2f}"
            lines.append(txt)
        lines.append(f"\ntime   : {self.seconds:.2f} s")
        return "\n".join(lines)


def align(
    sdmap: SDMap,
    hdmap: HDMap,
    fit: str = "none",
    reference: str = "lanes",
    robust: str = "trimmed",
    trim: float = DEFAULT_TRIM,
    huber_m: float = DEFAULT_HUBER_M,
    spacing_m: float = DEFAULT_SPACING_M,
    margin_m: float = DEFAULT_MARGIN_M,
    reach_m: float = DEFAULT_REACH_M,
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
    grid_cells: int = DEFAULT_GRID_CELLS,
    *,
    force: bool = False,
    progress: bool | None = False,
) -> AlignmentReport:
    """Distances between ``sdmap``'s centre lines and ``hdmap`` before (and after) a ``fit``.

    Both maps must be in the same city frame (metres). ``fit`` is one of ``none``, ``translation``,
    ``rigid``, ``similarity``; ``reference`` (``lanes`` or ``road_centre``) is what the fit pulls
    the SD points onto. See the module docstring for the statistics. Bad argument values:
    :class:`~sdprior.errors.ConfigError` naming the parameter; so is a ``spacing_m`` whose SD points
    (:func:`sampling_bytes`) would not fit in the available memory, unless ``force``. ``progress``: a
    tqdm bar of the steps on stderr (``None``: when stderr is a terminal).
    """
    started = time.perf_counter()
    check_fit_options(kind=fit, robust=robust, trim=trim, huber_m=huber_m, max_distance_m=max_distance_m)
    if reference not in REFERENCES:
        raise ConfigError(f"reference: unknown reference {reference!r}; use one of: {', '.join(REFERENCES)}")
    spacing_m = positive_float("spacing_m", spacing_m)
    margin_m = non_negative_float("margin_m", margin_m)
    reach_m = non_negative_float("reach_m", reach_m)
    grid_cells = positive_int("grid_cells", grid_cells)
    check_same_city(sdmap.city, hdmap.city)
    sd_lines = list(sdmap.lines)
    if not force:
        points = sample_count(sd_lines, spacing_m)
        check_memory(
            sampling_bytes(points),
            f"sampling the SD lines every spacing_m={spacing_m:g} m ({points:,} points)",
            "use a larger spacing_m, or force to run it anyway",
        )
    lanes = carriageway_lanes(hdmap)
    if not lanes:
        raise EmptyResultError(f"the HD map {hdmap.source} has no lane centre lines to align with")
    with _Steps(progress, 6 if fit != "none" else 4) as steps:
        steps.next("region")
        region = hd_region(hdmap, margin_m, reach_m)
        steps.next("sampling SD lines")
        pts, _ = sample_polylines(sd_lines, spacing_m)
        inside = shapely.contains_xy(region, pts[:, 0], pts[:, 1]) if len(pts) else np.zeros(0, dtype=bool)
        pts = pts[inside]
        if len(pts) < 3:
            raise EmptyResultError(
                f"no SD line lies on the HD map's roads (bounds {', '.join(f'{v:.0f}' for v in hdmap.bounds)}); "
                "are both maps of the same city and frame?"
            )
        steps.next("indexing HD lines")
        lane_index = line_index(lanes)
        centre_index = line_index(road_centre_lines(hdmap))
        target = lane_index if reference == "lanes" else centre_index
        lane_pts, _ = sample_polylines(lanes, 1.0)
        pivot = (float(pts[:, 0].mean()), float(pts[:, 1].mean()))

        def measure(transform: Similarity2D) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
            moved = transform.apply(pts)
            d = {"lanes": lane_index.distance(moved), "road_centre": centre_index.distance(moved)}
            sd_index = line_index([transform.apply(line) for line in sd_lines])
            d["hd_to_sd"] = sd_index.distance(lane_pts)
            return {k: distance_stats(v) for k, v in d.items()}, d

        identity = Similarity2D(pivot=pivot)
        steps.next("measuring")
        stats_before, d_before = measure(identity)
        stats = {"before": stats_before}
        columns = {"before": d_before[reference]}
        transform, icp_info = identity, {"iterations": 0, "converged": True, "inliers": 0, "last_step_m": 0.0}
        if fit != "none":
            steps.next(f"fitting ({fit})")
            result = fit_icp(
                pts, target, fit, robust=robust, trim=trim, huber_m=huber_m, max_distance_m=max_distance_m, pivot=pivot
            )
            transform = result.transform
            icp_info = {
                "iterations": result.iterations,
                "converged": result.converged,
                "inliers": result.inliers,
                "last_step_m": result.last_step_m,
            }
            steps.next("measuring the fit")
            stats["after"], d_after = measure(transform)
            columns["after"] = d_after[reference]
    return AlignmentReport(
        fit=fit,
        reference=reference,
        transform=transform,
        settings={
            "spacing_m": spacing_m,
            "margin_m": margin_m,
            "reach_m": reach_m,
            "max_distance_m": max_distance_m,
            "robust": robust,
            "trim": trim,
            "huber_m": huber_m,
        },
        stats=stats,
        grid=grid_stats(pts, columns, hdmap.bounds, grid_cells),
        histogram={k: histogram(v) for k, v in columns.items()},
        icp=icp_info,
        hdmap=hdmap.summary(),
        sdmap={
            "source": str(sdmap.path) if sdmap.path else None,
            "city": sdmap.city,
            "lines": len(sd_lines),
            "sha256": sdmap.sha256,
        },
        seconds=time.perf_counter() - started,
        sd_lines=sd_lines,
        sd_points=pts,
    )


#: memory per sampled SD point while :func:`align` samples and filters them (bytes; measured about 48)
BYTES_PER_SD_POINT = 64


def sample_count(lines: Sequence[np.ndarray], spacing_m: float) -> int:
    """How many points :func:`~sdprior.geometry.sample_polylines` gives ``lines`` every ``spacing_m``
    metres (``ceil(L / spacing) + 1`` per line of length L), without making them."""
    total = 0.0
    for line in lines:
        array = np.asarray(line, dtype=np.float64)
        if len(array) >= 2:
            length = float(np.hypot(*np.diff(array[:, :2], axis=0).T).sum())
            if length > 0:
                total += math.ceil(length / spacing_m) + 1
    return int(total)


def sampling_bytes(points: int) -> int:
    """Memory (bytes) :func:`align` needs for ``points`` sampled SD points."""
    return int(points) * BYTES_PER_SD_POINT


class _Steps:
    """A tqdm bar of :func:`align`'s steps, named as they start (nothing when ``progress`` is False)."""

    def __init__(self, progress: bool | None, total: int) -> None:
        self.bar: Any = None
        self.started = False
        if progress is not False:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="align", unit=" steps", disable=None if progress is None else False)

    def __enter__(self) -> _Steps:
        return self

    def next(self, name: str) -> None:
        if self.bar is not None:
            self.bar.set_description(f"align: {name}", refresh=not self.started)
            if self.started:
                self.bar.update(1)  # the previous step is done; shows this one's name
            self.started = True

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            if exc[0] is None:
                self.bar.update(self.bar.total - self.bar.n)
            self.bar.close()


def check_same_city(sd_city: str | None, hd_city: str | None) -> None:
    """:class:`~sdprior.errors.ConfigError` when an SD store and an HD map are of different registry cities
    (nothing is checked when either city is unknown or not in the registry)."""
    if not sd_city or not hd_city:
        return
    from ..cities import get_city  # pyproj: only when both cities are known

    try:
        sd_name, hd_name = get_city(sd_city).name, get_city(hd_city).name
    except CityError:
        return
    if sd_name != hd_name:
        raise ConfigError(f"the SD store is for city {sd_name!r} but the HD map is of {hd_name!r}")
