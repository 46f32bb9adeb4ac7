"""Line ends hidden under another class's pixels.

P-MapNet's segmentation keeps one class per pixel (soft-max, arg-max), so where lines of two classes
overlap only one is seen: a ped crossing's short sides lie along the curb and vanish under the
boundary, a divider vanishes under every crossing it passes. The centre line of the visible part then
stops where the other class's pixels begin. Two steps use the arg-max ``label`` map to give those
parts back (all in pixels, ``(column, row)`` coordinates):

- :func:`extend_ends`: where an open line runs into another class's pixels (a *cover*) its end goes on
  under it, along its end direction, to the middle of the covered run (a crossing's side ends on the
  curb's centre line; the run is the other line's width), and to the patch edge where the cover
  reaches it. Elsewhere the end goes to the centre of the line's round cap (OpenCV's thick lines, as
  the GT rasters are drawn), which is the line's own end: thinning leaves some ends there and eats
  into others;
- :func:`covered`: how much of a straight gap between two ends lies on pixels of some class; a gap
  that is covered is bridged however long it is (:func:`pmapnet.vectorize.trace.join_pieces`), as the
  line is only hidden there.
"""

from __future__ import annotations

import numpy as np

#: an end's direction is that of its last this many pixels (a thinned line's last few pixels bend
#: towards a corner of the line's end)
END_PX = 8

#: sampling step along a march or a gap (pixels)
STEP_PX = 0.5

#: farthest a line end is followed under a cover (pixels; a boundary or crossing is ~5 px wide)
MAX_COVER_PX = 24.0


def _sample(label: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``label`` at the pixels nearest ``xy`` (..., 2) (column, row); -1 outside the patch."""
    h, w = label.shape
    c = np.floor(xy[..., 0] + 0.5).astype(np.int64)
    r = np.floor(xy[..., 1] + 0.5).astype(np.int64)
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    out = np.full(c.shape, -1, np.int64)
    out[inside] = label[r[inside], c[inside]]
    return out


def extend_ends(
    lines: list[np.ndarray],
    line_ids: np.ndarray,
    channels: np.ndarray,
    label: np.ndarray,
    instance: np.ndarray,
    half_width: list[np.ndarray],
) -> list[np.ndarray]:
    """Each open line of ``lines`` with both ends moved outwards along its end direction (the last
    ~3 pixels): past its own mask's remaining half width (``half_width[k]``: the distance transform of
    the line's class mask with touching instances parted, pixels), less half a pixel; and where its own
    instance's pixels (``instance`` == ``line_ids[k]``; ``instance``: (H, W) the instance of each
    pixel's arg-max class) give way to another class's (``label`` > 0, not ``channels[k]``, the line's
    arg-max channel), to the middle of that covered run, or to the patch edge if the cover reaches it.
    Another instance of the line's own class stops it (lines that meet). Rings are left as they are;
    ends stay inside the patch."""
    h, w = label.shape
    out = [np.asarray(line, np.float64).copy() for line in lines]
    open_lines: list[int] = []
    for k, line in enumerate(out):
        if len(line) < 2 or line[0].tolist() == line[-1].tolist():  # a ring (np.array_equal, faster on two points)
            continue
        if len(line) > 3 * END_PX:  # the last pixels put back on the end's axis (thinning forks them)
            for end, skip in ((0, 1), (-1, -1)):
                near, far = line[end + END_PX * skip], line[end + 2 * END_PX * skip]
                norm = float(np.hypot(*(near - far)))
                if norm > 0:
                    unit = (near - far) / norm
                    line[end] = near + unit * max(float(np.dot(line[end] - near, unit)), 0.0)
                    line[end + skip : end + END_PX * skip : skip] = near
            moved = np.ones(len(line), bool)  # consecutive repeats dropped
            np.any(line[1:] != line[:-1], axis=1, out=moved[1:])
            out[k] = line = line[moved]
        open_lines.append(k)
    if not open_lines:
        return out
    # both ends of every open line at once (end 0, then its last point): the tip and the point ``back``
    # pixels inside it, on the lines' points stacked
    count = np.array([len(out[k]) for k in open_lines])
    first = np.r_[0, np.cumsum(count)[:-1]]
    back = np.maximum(np.minimum(END_PX, (count - 1) // 2), 1)
    at_end = np.column_stack([np.zeros_like(count), count - 1]).ravel()  # index in its line
    at_inner = np.column_stack([back, count - 1 - back]).ravel()
    stacked = np.concatenate([out[k] for k in open_lines])
    ends, inner_all = stacked[np.repeat(first, 2) + at_end], stacked[np.repeat(first, 2) + at_inner]
    d = ends - inner_all
    span = np.hypot(d[:, 0], d[:, 1])
    has_dir = span > 0
    if not has_dir.any():
        return out
    tip, inner_xy = ends[has_dir], inner_all[has_dir]
    unit = d[has_dir] / span[has_dir][:, None]
    owner = np.repeat(open_lines, 2)[has_dir].tolist()
    which = at_end[has_dir].tolist()
    own, own_id = np.asarray(channels)[owner], np.asarray(line_ids)[owner]
    steps = np.arange(0.0, MAX_COVER_PX + STEP_PX, STEP_PX)
    xy = tip[:, None, :] + steps[None, :, None] * unit[:, None, :]  # (n, s, 2)
    seen = _sample(label, xy)
    mine = _sample(instance, xy) == own_id[:, None]
    # the visible end: the first sample off the line's own class (past the tip itself)
    off = ~mine
    off[:, 0] = False
    first_off = np.where(off.any(axis=1), off.argmax(axis=1), steps.size - 1)
    cover = (seen > 0) & (seen != own[:, None])
    n = tip.shape[0]
    rows = np.arange(n)
    starts_cover = cover[rows, first_off]
    # the covered run from first_off on: its first sample that is not cover (background, own, outside)
    run = cover.copy()
    run[steps[None, :] < steps[first_off][:, None]] = True
    not_run = ~run
    has_end = not_run.any(axis=1)
    run_end = np.where(has_end, not_run.argmax(axis=1), steps.size - 1)
    outside = seen[rows, run_end] < 0
    visible = steps[first_off] - STEP_PX  # the last own sample
    under = np.where(outside, steps[run_end], visible + 0.5 * (steps[run_end] - visible))
    # without a cover: the end goes to the centre of the line's round cap (cv2.polylines' caps, as
    # P-MapNet's and sdprior's rasters draw them), the line's own end: the last own pixel less the line's
    # half width (its distance transform at the end's inner point, less the pixel it counts itself);
    # thinning leaves some ends there already and eats into others (Zhang-Suen is not symmetric)
    at_row = np.clip(np.round(inner_xy[:, 1]).astype(np.int64), 0, h - 1).tolist()
    at_col = np.clip(np.round(inner_xy[:, 0]).astype(np.int64), 0, w - 1).tolist()
    half = np.array([float(half_width[k][r, c]) for k, r, c in zip(owner, at_row, at_col)]) - 1.0
    plain = np.maximum(visible - np.maximum(half, 0.0), 0.0)
    reach = np.where(starts_cover & has_end, np.maximum(under, plain), plain)
    moved = np.clip(tip + unit * reach[:, None], [-0.5, -0.5], [w - 0.5, h - 0.5])
    for k, end, point in zip(owner, which, moved):
        out[k][end] = point
    return out


def covered(label: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each pair of points ``a`` (n, 2), ``b`` (n, 2) (column, row), the fraction of the straight
    segment between them that lies on pixels of some class (``label`` > 0) or outside the patch."""
    if a.shape[0] == 0:
        return np.zeros(0)
    length = np.hypot(*(b - a).T)
    count = int(np.ceil(length.max() / STEP_PX)) + 1
    t = np.linspace(0.0, 1.0, max(count, 2))
    xy = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    seen = _sample(label, xy)
    return ((seen != 0).sum(axis=1)) / t.size
