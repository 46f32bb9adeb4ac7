"""Summaries of SD↔HD distances: quantiles, a histogram and per-region statistics (metres)."""

from __future__ import annotations

from typing import Any

import numpy as np

#: histogram bin edges (metres); the last bin is open
HISTOGRAM_EDGES_M = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.5, 10.0, np.inf)


def distance_stats(d: np.ndarray) -> dict[str, Any]:
    """Count, median, p90, mean (metres) and the shares within 1 m and 2 m of finite distances ``d``."""
    d = np.asarray(d, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"count": 0, "median_m": None, "p90_m": None, "mean_m": None, "within_1m": None, "within_2m": None}
    return {
        "count": int(d.size),
        "median_m": round(float(np.median(d)), 4),
        "p90_m": round(float(np.percentile(d, 90)), 4),
        "mean_m": round(float(d.mean()), 4),
        "within_1m": round(float(np.mean(d <= 1.0)), 4),
        "within_2m": round(float(np.mean(d <= 2.0)), 4),
    }


def histogram(d: np.ndarray) -> list[int]:
    """Counts of ``d`` in the bins of :data:`HISTOGRAM_EDGES_M`."""
    d = np.asarray(d, dtype=np.float64)
    return np.histogram(d[np.isfinite(d)], bins=np.asarray(HISTOGRAM_EDGES_M))[0].astype(int).tolist()


def histogram_lines(columns: dict[str, list[int]], width: int = 30) -> list[str]:
    """Text histogram, one row per bin, one bar per column (e.g. before / after)."""
    peak = max((max(c) for c in columns.values() if c), default=0) or 1
    rows = []
    for i, (lo, hi) in enumerate(zip(HISTOGRAM_EDGES_M[:-1], HISTOGRAM_EDGES_M[1:])):
        label = f"{lo:4.1f} - {hi:4.1f} m" if np.isfinite(hi) else f"     >= {lo:4.1f} m"
        bars = [f"{'#' * round(width * c[i] / peak):<{width}} {c[i]:6d}" for c in columns.values()]
        rows.append(f"  {label} " + " | ".join(bars))
    return rows


def grid_stats(
    xy: np.ndarray,
    columns: dict[str, np.ndarray],
    bounds: tuple[float, float, float, float],
    cells: int = 3,
) -> list[dict[str, Any]]:
    """Median and p90 of each distance column in a ``cells`` × ``cells`` grid over ``bounds``.

    Rows are listed from the south-west cell, west to east, then south to north; empty cells are
    left out. Each entry has ``row``, ``col``, its ``box`` and ``count``, then per column
    ``<name>_median_m`` and ``<name>_p90_m``.
    """
    xmin, ymin, xmax, ymax = bounds
    sx = max(xmax - xmin, 1e-9) / cells
    sy = max(ymax - ymin, 1e-9) / cells
    col = np.clip(((xy[:, 0] - xmin) // sx).astype(int), 0, cells - 1)
    row = np.clip(((xy[:, 1] - ymin) // sy).astype(int), 0, cells - 1)
    out = []
    for r in range(cells):
        for c in range(cells):
            sel = (row == r) & (col == c)
            if not sel.any():
                continue
            entry: dict[str, Any] = {
                "row": r,
                "col": c,
                "box": [xmin + c * sx, ymin + r * sy, xmin + (c + 1) * sx, ymin + (r + 1) * sy],
                "count": int(sel.sum()),
            }
            for name, d in columns.items():
                entry[f"{name}_median_m"] = round(float(np.median(d[sel])), 3)
                entry[f"{name}_p90_m"] = round(float(np.percentile(d[sel], 90)), 3)
            out.append(entry)
    return out
