"""SD-map patches as vectors: each ego patch's SD polylines with their OSM attributes (torch-free).

Three steps, each usable alone:

1. :func:`sd_patch_vectors`: for each pose, the store's polylines clipped to the ego patch (x forward,
   y left, metres), from the same poses and the same misalignment noise (:class:`sdprior.grid.PoseNoise`)
   as :func:`sdprior.rasterize`, so that drawing them with the raster engine (:func:`rasterize_vectors`)
   gives the raster. Each piece keeps the way's point order (its *drawing direction*) and carries one
   integer code per attribute of :data:`SD_ATTRIBUTES`.
2. :func:`sd_tokens`: the batch form of one sample: pieces split so that no token covers more than
   ``max_length_m`` metres of road, each resampled to ``points`` points evenly spaced by arc length
   (SMERF: 11), padded (or cut) to ``cap`` tokens with a mask and the number dropped.
3. :func:`perturb_points` / :func:`perturb_vectors`: an ego-frame pose perturbation (dx, dy metres,
   dyaw degrees: what :meth:`PoseNoise.offsets <sdprior.grid.PoseNoise.offsets>` draws and what
   ``pmapnet``'s online noise applies to the pose before it re-draws the raster) applied to ego points,
   so that vectors move exactly as the raster does.

The attribute vocabulary (codes, their labels, the oneway normalisation): :mod:`sdprior.vectors.sd_vocabulary`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import shapely

from ..errors import ConfigError
from ..grid import EgoGrid, PoseNoise, RasterSpec, non_negative_float, positive_float, positive_int
from ..poses.check import as_poses, as_sample_indices
from .sd_vocabulary import (  # noqa: F401  (re-exported: the vocabulary is part of this module's API)
    BACKWARD,
    BOTH,
    FORWARD,
    LAYER_RANGE,
    MAX_LANES,
    SD_ATTRIBUTES,
    SD_VOCABULARY,
    SD_VOCABULARY_SIZES,
    SD_VOCABULARY_VERSION,
    STORE_ATTRIBUTE_COLUMNS,
    UNKNOWN,
    attribute_codes,
    check_store_attributes,
    decode_attribute,
    encode_attribute,
    label_codes,
    reverse_oneway,
)

#: default points per token (SMERF's 11) and longest stretch of road one token covers (metres)
DEFAULT_TOKEN_POINTS = 11
DEFAULT_MAX_LENGTH_M = 30.0
#: default tokens per sample (padded to it; more are dropped, the farthest from the ego first)
DEFAULT_TOKEN_CAP = 200


class SDPatch(NamedTuple):
    """One sample's SD vectors: ``pieces``, (K_i >= 2, 2) float64 ego points (x forward, y left, metres) in
    the drawing direction; ``attributes``, (P, A) int64 codes of :data:`SD_ATTRIBUTES`, one row per piece."""

    pieces: list[np.ndarray]
    attributes: np.ndarray


class SDTokens(NamedTuple):
    """One sample's tokens (:func:`sd_tokens`): ``points`` (P, K, 2) float32 ego metres, ``attributes``
    (P, A) int64, ``mask`` (P,) bool (True = a real token, False = padding), ``dropped`` (tokens over the cap)."""

    points: np.ndarray
    attributes: np.ndarray
    mask: np.ndarray
    dropped: int


# -- drawing direction -------------------------------------------------------------------------------


def reverse_pieces(pieces: Sequence[np.ndarray], attributes: npt.ArrayLike) -> SDPatch:
    """The same pieces drawn the other way round: points reversed, ``oneway`` forward <-> backward."""
    attributes = np.array(attributes, dtype=np.int64, copy=True).reshape(len(pieces), len(SD_ATTRIBUTES))
    column = SD_ATTRIBUTES.index("oneway")
    attributes[:, column] = reverse_oneway(attributes[:, column])
    return SDPatch([np.asarray(p)[::-1].copy() for p in pieces], attributes)


# -- clipping ------------------------------------------------------------------------------------------


def _box(grid: EgoGrid, margin_m: float) -> tuple[float, float, float, float]:
    hx, hy = 0.5 * grid.range_x + margin_m, 0.5 * grid.range_y + margin_m
    return (-hx, -hy, hx, hy)


def _lines_of(flat: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
    """LineStrings of the points ``flat`` grouped by ``owner`` (0..n-1, sorted)."""
    if not len(flat):
        return np.empty(0, dtype=object)
    return np.asarray(shapely.linestrings(flat, indices=owner), dtype=object)


def _clip(lines: np.ndarray, owner: np.ndarray, box: tuple[float, float, float, float]) -> tuple[list, np.ndarray]:
    """Parts of ``lines`` (ego LineStrings) inside ``box``: (pieces, index of the line each came from).

    GEOS's rectangle clipping (``clip_by_rect``) walks each line in its own order, so every part keeps
    its line's drawing direction; parts that are points or of zero length are dropped.
    """
    if not len(lines):
        return [], np.zeros(0, dtype=np.int64)
    clipped = shapely.clip_by_rect(lines, *box)
    parts, index = shapely.get_parts(clipped, return_index=True)
    parts, inner = shapely.get_parts(parts, return_index=True)  # collections of lines and points
    index = index[inner]
    keep = (shapely.get_type_id(parts) == 1) & (shapely.length(parts) > 0)
    parts, index = parts[keep], index[keep]
    coords, at = shapely.get_coordinates(parts, return_index=True)
    cuts = np.flatnonzero(np.diff(at)) + 1
    pieces = np.split(coords, cuts) if len(coords) else []
    return pieces, owner[index]


def clip_to_patch(
    pieces: Sequence[np.ndarray], attributes: npt.ArrayLike, grid: EgoGrid, margin_m: float = 0.0
) -> SDPatch:
    """Ego pieces cut to the patch of ``grid`` grown by ``margin_m`` metres on every side; each part keeps
    its piece's attributes and drawing direction."""
    attributes = np.asarray(attributes, dtype=np.int64).reshape(len(pieces), len(SD_ATTRIBUTES))
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in pieces]
    if not arrays:
        return SDPatch([], attributes[:0].copy())
    sizes = np.array([len(a) for a in arrays])
    flat = np.concatenate(arrays)
    lines = _lines_of(flat, np.repeat(np.arange(len(arrays)), sizes), len(arrays))
    parts, owner = _clip(lines, np.arange(len(arrays)), _box(grid, non_negative_float("margin_m", margin_m)))
    return SDPatch(parts, attributes[owner].copy())


def sd_patch_vectors(
    sdmap: Any,
    poses: npt.ArrayLike,
    grid: EgoGrid | RasterSpec,
    noise: PoseNoise | None = None,
    sample_ids: npt.ArrayLike | None = None,
    *,
    margin_m: float = 0.0,
) -> list[SDPatch]:
    """Per pose, ``sdmap``'s polylines clipped to the ego patch, with their attribute codes.

    ``sdmap``: an :class:`~sdprior.store.SDMap` with the OSM attribute columns (else one-line
    :class:`~sdprior.errors.InputFileError`) or a store path. ``poses``: (N, 3) city x, y (metres), yaw
    (degrees CCW from east). ``grid``: the patch (an :class:`~sdprior.grid.EgoGrid`, or a
    :class:`~sdprior.grid.RasterSpec`'s grid). ``noise`` and ``sample_ids`` (the samples' global integer
    indices that seed the noise, default ``arange(N)``: :func:`sdprior.rasterize`'s ``sample_indices``)
    move each pose exactly as the raster's. ``margin_m``: clip to the patch grown by that many metres on
    every side (room for a later perturbation, :func:`perturb_vectors`).

    Returns one :class:`SDPatch` per pose: pieces in the ego frame of the (perturbed) pose, x forward,
    y left, metres, in the ways' point order, way by way in store order. Poses outside the store's clip
    box get no piece and one :class:`~sdprior.raster.poses.FarPoseWarning`, as their rasters are empty.
    """
    if isinstance(sdmap, (str, os.PathLike)):
        from ..store import load_sdmap

        sdmap = load_sdmap(sdmap)
    grid = grid.grid if isinstance(grid, RasterSpec) else grid
    if not isinstance(grid, EgoGrid):
        raise ConfigError(f"grid must be an EgoGrid or a RasterSpec; got {type(grid).__name__}")
    patches, _ = clip_patches(sdmap, poses, grid, noise, sample_ids, margin_m=margin_m)
    codes = attribute_codes(sdmap)
    return [SDPatch(pieces, codes[rows]) for pieces, rows in patches]


def clip_patches(
    sdmap: Any,
    poses: npt.ArrayLike,
    grid: EgoGrid,
    noise: PoseNoise | None = None,
    sample_ids: npt.ArrayLike | None = None,
    *,
    margin_m: float = 0.0,
) -> tuple[list[tuple[list[np.ndarray], np.ndarray]], np.ndarray]:
    """:func:`sd_patch_vectors` before the attribute codes: per pose (pieces, the store row (way) of each
    piece), and the (N, 3) poses the pieces are drawn at (``noise`` applied)."""
    from ..raster.engine import patch_boxes
    from ..raster.poses import far_pose_mask, warn_far
    from ..raster.sd import sd_index

    check_store_attributes(sdmap)
    margin_m = non_negative_float("margin_m", margin_m)
    pose_array = as_poses(poses)
    indices = as_sample_indices(sample_ids, len(pose_array))
    noise = noise if noise is not None else PoseNoise()
    drawn = noise.apply(pose_array, indices)
    out: list[tuple[list[np.ndarray], np.ndarray]] = [([], np.zeros(0, dtype=np.int64)) for _ in pose_array]
    box = getattr(sdmap, "clip_bounds", None)
    far = far_pose_mask(pose_array, box)
    if box is not None and far.any():
        warn_far(far, "the SD map's clip box", box)
    index = sd_index(sdmap)
    sample, piece = index.query(patch_boxes(drawn, grid, margin_m + 1.0))
    near = ~far[sample]
    pairs = np.unique(np.stack((sample[near], index.line[piece[near]]), axis=1), axis=0)  # (pose, line), sorted
    if not len(pairs):
        return out, drawn
    lines, line_row = sdmap.lines, np.asarray(sdmap.line_row)
    pose_of, line_of = pairs[:, 0], pairs[:, 1]
    sizes = np.array([len(lines[k]) for k in line_of.tolist()])
    flat = np.concatenate([lines[k] for k in line_of.tolist()])
    owner = np.repeat(np.arange(len(pairs)), sizes)
    p = drawn[pose_of][owner]
    yaw = np.radians(p[:, 2])
    cos, sin = np.cos(yaw), np.sin(yaw)
    dx, dy = flat[:, 0] - p[:, 0], flat[:, 1] - p[:, 1]
    ego = np.column_stack((cos * dx + sin * dy, -sin * dx + cos * dy))
    pieces, pair = _clip(_lines_of(ego, owner, len(pairs)), np.arange(len(pairs)), _box(grid, margin_m))
    # pairs are sorted by pose, then line: the pieces come pose by pose, way by way
    rows = line_row[line_of[pair]] if len(pair) else np.zeros(0, dtype=np.int64)
    owners = pose_of[pair] if len(pair) else np.zeros(0, dtype=np.int64)
    bounds = np.searchsorted(owners, np.arange(len(pose_array) + 1))
    for k in np.flatnonzero(np.diff(bounds)).tolist():
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        out[k] = (pieces[lo:hi], np.asarray(rows[lo:hi], dtype=np.int64))
    return out, drawn


# -- drawing -----------------------------------------------------------------------------------------


def rasterize_vectors(patches: Sequence[SDPatch | tuple[Sequence[np.ndarray], Any]], spec: RasterSpec) -> np.ndarray:
    """(N, C, H, W) uint8 rasters of per-sample ego pieces, drawn by the raster engine of
    :func:`sdprior.rasterize` with ``spec`` (``skeleton``, ``category`` (the pieces' category codes) or
    ``direction``; not ``distance``). Pieces of :func:`sd_patch_vectors` give that function's raster."""
    from ..geometry import SegmentIndex
    from ..raster import engine

    if spec.channels == "distance":
        raise ConfigError("rasterize_vectors draws skeleton, category or direction rasters, not distance")
    grid, n_planes = spec.grid, spec.n_channels
    out = np.zeros((len(patches), n_planes, *grid.shape), dtype=np.uint8)
    origin = np.zeros((1, 3))
    category = SD_ATTRIBUTES.index("category")
    for k, (pieces, attributes) in enumerate(patches):
        if not len(pieces):
            continue
        codes = np.asarray(attributes, dtype=np.int64).reshape(len(pieces), -1)[:, category]
        labels = np.where(codes > 0, codes - 1, SD_VOCABULARY["category"].index("special") - 1)
        index = SegmentIndex.build(list(pieces), labels)
        selection = engine.select(index, origin, grid, spec.thickness_px)
        if spec.channels == "skeleton":
            plane, pixels = np.zeros(len(selection.piece), dtype=np.int64), selection.pixels
        elif spec.channels == "category":
            plane, pixels = index.label[selection.piece], selection.pixels
        else:
            _, plane, pixels = engine.both_direction_planes(index, selection, origin, n_planes)
        engine.draw(out[k], plane, pixels, spec.thickness_px)
    return out


# -- tokens ------------------------------------------------------------------------------------------


def sd_tokens(
    pieces: Sequence[np.ndarray],
    attributes: npt.ArrayLike,
    points: int = DEFAULT_TOKEN_POINTS,
    max_length_m: float | None = DEFAULT_MAX_LENGTH_M,
    cap: int | None = DEFAULT_TOKEN_CAP,
) -> SDTokens:
    """The tokens of one sample's pieces: each piece cut into ``ceil(length / max_length_m)`` stretches of
    equal length (``None``: never cut), each resampled to ``points`` points evenly spaced by arc length
    (both ends kept, in the drawing direction), with its piece's attribute row.

    Returns :class:`SDTokens`: (P, K, 2) float32 points, (P, A) int64 attributes, (P,) bool mask and the
    number of tokens dropped; P = ``cap`` (tokens padded with zeros and mask False), or the token count
    when ``cap`` is ``None``. Over the cap, the tokens farthest from the ego (by their nearest point) are
    dropped and the others keep their order. Zero-length pieces give no token. Vectorised: one
    ``np.interp`` over all tokens' points.
    """
    k = positive_int("points", points)
    if k < 2:
        raise ConfigError(f"points must be at least 2 (a token is a polyline); got {points!r}")
    step = None if max_length_m is None else positive_float("max_length_m", max_length_m)
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, (int, np.integer)) or cap < 0):
        raise ConfigError(f"cap must be a non-negative integer or None; got {cap!r}")
    n_attr = len(SD_ATTRIBUTES)
    attributes = np.asarray(attributes, dtype=np.int64).reshape(-1, n_attr) if len(pieces) else np.zeros((0, n_attr))
    if len(attributes) != len(pieces):
        raise ConfigError(f"{len(pieces)} pieces but {len(attributes)} attribute rows; need one row per piece")
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in pieces]
    arrays_ok = [a for a in arrays if len(a) >= 2]
    if len(arrays_ok) != len(arrays):
        raise ConfigError("every piece must be a (K >= 2, 2) array of ego points")
    tok_points, tok_attr = _resample(arrays, attributes.astype(np.int64), k, step)
    dropped = 0
    if cap is not None and len(tok_points) > cap:
        distance = np.hypot(tok_points[..., 0], tok_points[..., 1]).min(axis=1)
        keep = np.sort(np.argsort(distance, kind="stable")[: int(cap)])
        dropped = len(tok_points) - int(cap)
        tok_points, tok_attr = tok_points[keep], tok_attr[keep]
    size = len(tok_points) if cap is None else int(cap)
    out_points = np.zeros((size, k, 2), dtype=np.float32)
    out_attr = np.zeros((size, n_attr), dtype=np.int64)
    mask = np.zeros(size, dtype=bool)
    out_points[: len(tok_points)] = tok_points
    out_attr[: len(tok_points)] = tok_attr
    mask[: len(tok_points)] = True
    return SDTokens(out_points, out_attr, mask, dropped)


def _resample(
    arrays: list[np.ndarray], attributes: np.ndarray, k: int, step: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """(T, k, 2) float64 token points and (T, A) attributes of the pieces (see :func:`sd_tokens`)."""
    n_attr = attributes.shape[1] if attributes.ndim == 2 else len(SD_ATTRIBUTES)
    if not arrays:
        return np.zeros((0, k, 2)), np.zeros((0, n_attr), dtype=np.int64)
    sizes = np.array([len(a) for a in arrays])
    flat = np.concatenate(arrays)
    owner = np.repeat(np.arange(len(arrays)), sizes)
    seg = np.hypot(*np.diff(flat, axis=0).T)
    seg[owner[1:] != owner[:-1]] = 0.0  # no segment joins two pieces
    cumulative = np.concatenate(([0.0], np.cumsum(seg)))
    first = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    start_s = cumulative[first]
    length = cumulative[first + sizes - 1] - start_s
    # pieces laid end to end on one axis, one metre apart, so that np.interp never mixes two pieces
    gap = np.arange(len(arrays), dtype=np.float64)[owner]
    axis = cumulative + gap
    real = length > 0
    n_tokens = np.where(real, 1 if step is None else np.maximum(1, np.ceil(length / (step or 1.0) - 1e-9)), 0)
    n_tokens = n_tokens.astype(np.int64)
    piece_of = np.repeat(np.arange(len(arrays)), n_tokens)
    if not len(piece_of):
        return np.zeros((0, k, 2)), np.zeros((0, n_attr), dtype=np.int64)
    t_first = np.cumsum(n_tokens) - n_tokens
    j = np.arange(len(piece_of)) - t_first[piece_of]  # token j of its piece
    n = n_tokens[piece_of]
    fractions = (j[:, None] + np.linspace(0.0, 1.0, k)[None, :]) / n[:, None]  # (T, k) in [0, 1]
    where = start_s[piece_of, None] + np.arange(len(arrays), dtype=np.float64)[piece_of, None]
    target = where + fractions * length[piece_of, None]
    xs = np.interp(target.ravel(), axis, flat[:, 0]).reshape(target.shape)
    ys = np.interp(target.ravel(), axis, flat[:, 1]).reshape(target.shape)
    return np.stack((xs, ys), axis=-1), attributes[piece_of]


# -- perturbation ------------------------------------------------------------------------------------


def _offset(offset: npt.ArrayLike) -> np.ndarray:
    array = np.asarray(offset, dtype=np.float64)
    if array.shape[-1:] != (3,) or not np.isfinite(array).all():
        raise ConfigError(f"offset must be (dx, dy metres, dyaw degrees), finite; got shape {array.shape}")
    return array


def perturb_points(points: npt.ArrayLike, offset: npt.ArrayLike) -> np.ndarray:
    """Ego points (..., 2) seen from the pose perturbed by the ego-frame ``offset`` = (dx forward, dy left
    metres, dyaw degrees CCW): ``R(-dyaw) (p - (dx, dy))``.

    That is how a perturbation moves the raster: :meth:`PoseNoise.apply <sdprior.grid.PoseNoise.apply>`
    and ``pmapnet``'s ``shift_poses`` move the pose by (dx, dy) in its own frame and turn it by dyaw, and
    the raster is drawn from the moved pose. ``offset`` may be (3,) or (B, 3) for points (B, ..., 2).
    Keeps the dtype of float32 input.
    """
    array = np.asarray(points)
    off = _offset(offset)
    dtype = array.dtype if array.dtype in (np.float32, np.float64) else np.float64
    if off.ndim == 2:
        if array.ndim < 2 or array.shape[0] != len(off):
            raise ConfigError(f"a (B, 3) offset needs points (B, ..., 2); got {array.shape} for B = {len(off)}")
        off = off.reshape(len(off), *([1] * (array.ndim - 2)), 3)
    yaw = np.radians(off[..., 2])
    cos, sin = np.cos(yaw), np.sin(yaw)
    x = array[..., 0] - off[..., 0]
    y = array[..., 1] - off[..., 1]
    return np.stack((cos * x + sin * y, -sin * x + cos * y), axis=-1).astype(dtype, copy=False)


def margin_needed(offset: npt.ArrayLike, grid: EgoGrid) -> float:
    """Metres the clip box must reach beyond the patch so that the patch of the pose perturbed by
    ``offset`` (dx, dy m, dyaw deg; or (B, 3)) lies inside it: |(dx, dy)| + 2 sin(|dyaw| / 2) x the half
    diagonal (how far a patch corner moves)."""
    off = _offset(offset).reshape(-1, 3)
    turn = 2.0 * np.sin(np.radians(np.minimum(np.abs(off[:, 2]), 180.0)) / 2.0) * grid.half_diagonal
    return float(np.max(np.hypot(off[:, 0], off[:, 1]) + turn, initial=0.0))


class MarginWarning(UserWarning):
    """A perturbation moved the patch farther than the margin its vectors were clipped with: lines that
    entered the patch from beyond that margin are missing."""


def perturb_vectors(
    pieces: Sequence[np.ndarray],
    attributes: npt.ArrayLike,
    offset: npt.ArrayLike,
    grid: EgoGrid,
    margin_m: float | None = None,
) -> SDPatch:
    """The pieces seen from the pose perturbed by ``offset`` (:func:`perturb_points`), cut to the patch:
    exactly the vectors :func:`sd_patch_vectors` gives at the perturbed pose when ``pieces`` were clipped
    with a margin of at least :func:`margin_needed` (``margin_m``: the margin they were clipped with;
    a :class:`MarginWarning` when it is too small)."""
    if margin_m is not None and margin_needed(offset, grid) > margin_m + 1e-9:
        warnings.warn(  # one text per margin, so that Python shows it once, not once per sample
            f"a pose perturbation moved the patch corners beyond the {margin_m:g} m margin the SD vectors were "
            "clipped with: lines from beyond it are missing (a cache: rebuild it with a larger --sd-vectors-margin)",
            MarginWarning,
            stacklevel=2,
        )
    moved = [perturb_points(np.asarray(p, dtype=np.float64), offset) for p in pieces]
    return clip_to_patch(moved, attributes, grid)
