"""PNG of SD lines over the HD map, before and after the fit (OpenCV drawing, written atomically)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..atomicio import check_writable, write_bytes_atomic
from ..errors import OutputError
from ..hdmap.model import HDMap
from ..raster import colours
from .core import AlignmentReport

# the one colour key of every picture (sdprior.raster.colours), on its dark background
_HD_STYLE = tuple((name, colours.HD_CLASS_BGR[name], f"HD {name.replace('_', ' ')}") for name in colours.HD_CLASS_BGR)
_LANE = (110, 110, 110)  # HD lane centre lines: dim, under everything else
_SD_BEFORE = colours.SD_BGR
_SD_AFTER = colours.SD_ALIGNED_BGR
_BACKGROUND = colours.BACKGROUND_BGR
_TEXT = colours.TEXT_BGR


def render_alignment_png(
    report: AlignmentReport, hdmap: HDMap, out: str | Path, max_side_px: int = 1000, margin_m: float = 10.0
) -> None:
    """Draw ``report``'s SD lines over ``hdmap``: one panel before, one after the fit (if any)."""
    import cv2

    check_writable(out)
    xmin, ymin, xmax, ymax = hdmap.bounds
    xmin, ymin, xmax, ymax = xmin - margin_m, ymin - margin_m, xmax + margin_m, ymax + margin_m
    scale = max_side_px / max(xmax - xmin, ymax - ymin, 1.0)  # pixels per metre
    width, height = int(np.ceil((xmax - xmin) * scale)), int(np.ceil((ymax - ymin) * scale))

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return np.round(np.column_stack([(xy[:, 0] - xmin) * scale, (ymax - xy[:, 1]) * scale]) * 4).astype(np.int32)

    def polylines(img: np.ndarray, lines: Sequence[np.ndarray], colour: tuple[int, int, int], thickness: int) -> None:
        pts = [to_px(line) for line in lines if len(line) >= 2]
        if pts:
            cv2.polylines(img, pts, False, colour, thickness, cv2.LINE_AA, shift=2)

    base = np.full((height, width, 3), _BACKGROUND, np.uint8)
    polylines(base, hdmap.lane_centerlines, _LANE, 1)
    for name, colour, _ in _HD_STYLE:
        polylines(base, hdmap.class_lines.get(name, []), colour, 1)

    panels = []
    sd_lines = list(report.sd_lines)
    before = report.stats["before"][report.reference]
    panel = base.copy()
    polylines(panel, sd_lines, _SD_BEFORE, 2)
    panels.append(
        _decorate(panel, f"before: SD -> {report.reference} median {before['median_m']:.2f} m", _SD_BEFORE, scale)
    )
    if report.fit != "none":
        after = report.stats["after"][report.reference]
        panel = base.copy()
        polylines(panel, [report.transform.apply(line) for line in sd_lines], _SD_AFTER, 2)
        t = report.transform
        title = (
            f"after {report.fit}: median {after['median_m']:.2f} m  "
            f"(tx {t.tx:+.2f} m, ty {t.ty:+.2f} m, rot {t.rotation_deg:+.3f} deg, s {t.scale:.4f})"
        )
        panels.append(_decorate(panel, title, _SD_AFTER, scale))
    image = np.hstack([np.pad(p, ((0, 0), (0, 8), (0, 0)), constant_values=20) for p in panels])
    ok, blob = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - OpenCV fails only on absurd sizes
        raise OutputError(f"cannot encode {out} as PNG")
    write_bytes_atomic(out, blob.tobytes())


def _decorate(img: np.ndarray, title: str, sd_colour: tuple[int, int, int], scale: float) -> np.ndarray:
    """Title bar on top, legend bottom-left, scale bar bottom-right."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    width = img.shape[1]
    bar = np.full((28, width, 3), 20, np.uint8)
    cv2.putText(bar, title, (6, 19), font, 0.5, _TEXT, 1, cv2.LINE_AA)
    img = np.vstack([bar, img])
    entries = [("SD centre lines", sd_colour), ("HD lane centre lines", _LANE)] + [
        (label, c) for _, c, label in _HD_STYLE
    ]
    x0, y0 = 8, img.shape[0] - 8 - 16 * len(entries)
    cv2.rectangle(img, (x0 - 4, y0 - 14), (x0 + 190, img.shape[0] - 6), (20, 20, 20), -1)
    cv2.rectangle(img, (x0 - 4, y0 - 14), (x0 + 190, img.shape[0] - 6), (120, 120, 120), 1)
    for i, (label, colour) in enumerate(entries):
        y = y0 + 16 * i
        cv2.line(img, (x0, y - 4), (x0 + 24, y - 4), colour, 2, cv2.LINE_AA)
        cv2.putText(img, label, (x0 + 32, y), font, 0.4, _TEXT, 1, cv2.LINE_AA)
    metres = _nice_length(width / scale / 5)
    px = int(round(metres * scale))
    xr, yb = img.shape[1] - 12, img.shape[0] - 14
    cv2.rectangle(img, (xr - px - 6, yb - 20), (xr + 6, yb + 8), (20, 20, 20), -1)
    cv2.line(img, (xr - px, yb), (xr, yb), _TEXT, 2)
    for x in (xr - px, xr):
        cv2.line(img, (x, yb - 5), (x, yb + 5), _TEXT, 2)
    cv2.putText(img, f"{metres:g} m", (xr - px, yb - 8), font, 0.45, _TEXT, 1, cv2.LINE_AA)
    return img


def _nice_length(target_m: float) -> float:
    """1, 2 or 5 × a power of ten, not above ``target_m`` (at least 1 m)."""
    if target_m <= 1:
        return 1.0
    power = 10 ** np.floor(np.log10(target_m))
    return float(max(m * power for m in (1, 2, 5) if m * power <= target_m))
