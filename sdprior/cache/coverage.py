"""Do a cache's maps cover its samples? Checked once, before anything is written.

An HD map of another city than its samples, or an HD map / SD-map store whose extent misses every one
of its samples, would give a cache of empty targets or priors: :class:`~sdprior.errors.CacheError`.
Samples only partly outside a map give one warning for the whole build (the renderer's per-call
warnings are silenced while chunks are drawn).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..errors import CacheError, CityError
from ..grid import RasterSpec
from ..raster.poses import FarPoseWarning, far_pose_mask

if TYPE_CHECKING:
    from ..hdmap.model import HDMap
    from ..store import SDMap

Box = tuple[float, float, float, float]


def canonical_city(name: str | None) -> str | None:
    """The registry name of ``name`` (``boston`` -> ``boston-seaport``), or ``name`` where it is unknown."""
    if not name:
        return None
    from ..cities import load_registry

    try:
        return load_registry(None).get(name).name
    except CityError:
        return name


def _span(poses: np.ndarray) -> str:
    lo, hi = poses[:, :2].min(axis=0), poses[:, :2].max(axis=0)
    return f"x {lo[0]:.0f}..{hi[0]:.0f}, y {lo[1]:.0f}..{hi[1]:.0f} m"


def _box_text(box: Box) -> str:
    return f"x {box[0]:.0f}..{box[2]:.0f}, y {box[1]:.0f}..{box[3]:.0f} m"


def _grow(box: Sequence[float], by: float) -> Box:
    return (box[0] - by, box[1] - by, box[2] + by, box[3] + by)


def _check_extent(poses: np.ndarray, box: Box | None, what: str, empty: str) -> None:
    """Every pose outside ``box``: CacheError; some: one warning. ``box=None``: the map is empty."""
    if box is None or not all(np.isfinite(box)):
        raise CacheError(f"{what} is empty: the {len(poses)} samples it serves would all be blank")
    far = far_pose_mask(poses, box)
    if far.all():
        raise CacheError(
            f"{what} does not cover any of its {len(poses)} samples: they lie at {_span(poses)}, "
            f"it covers {_box_text(box)}; give the map of their area"
        )
    if far.any():
        warnings.warn(
            f"{int(far.sum())} of {len(poses)} samples lie outside {what} ({_box_text(box)}); their {empty} empty",
            FarPoseWarning,
            stacklevel=3,
        )


def hd_box(hdmap: HDMap, spec: RasterSpec) -> Box:
    """Where a pose gets HD targets: the map's bounds grown by the patch half-diagonal (as
    :func:`sdprior.rasterize_hdmap` draws them)."""
    return _grow(hdmap.bounds, spec.grid.half_diagonal)


def sd_box(sdmap: SDMap, spec: RasterSpec) -> Box | None:
    """Where a pose gets an SD prior (as :func:`sdprior.rasterize` decides): the store's clip box, else
    its lines' bounds grown by the patch half-diagonal (plus ``max_distance_m`` in ``distance`` mode);
    ``None`` for a store without lines."""
    if len(sdmap) == 0:
        return None
    if sdmap.clip_bounds is not None:
        return tuple(float(v) for v in sdmap.clip_bounds)  # type: ignore[return-value]
    grow = spec.grid.half_diagonal + (spec.max_distance_m if spec.channels == "distance" else 0.0)
    return _grow(sdmap.bounds, grow)


def check_hd_coverage(
    poses: np.ndarray,
    cities: Sequence[str | None],
    sample_ids: Sequence[str],
    hd_sources: Sequence[str | None],
    load: Callable[[str], HDMap],
    spec: RasterSpec,
) -> None:
    """Per HD source: its city is that of its samples (where both are known), and it covers at least one."""
    rows_of: dict[str, list[int]] = {}
    for row, source in enumerate(hd_sources):
        if source is not None:
            rows_of.setdefault(source, []).append(row)
    for source, rows in rows_of.items():
        hdmap = load(source)
        map_city = canonical_city(hdmap.city)
        if map_city is not None:
            for name in sorted({str(cities[row]) for row in rows if cities[row]}):
                city = canonical_city(name)
                if city != map_city:
                    row = next(r for r in rows if cities[r] == name)
                    raise CacheError(
                        f"the samples are in {city!r} but the HD map {source} is of {hdmap.city!r} "
                        f"(sample {sample_ids[row]!r}); give the HD map of their city"
                    )
        where = f"the HD map {source}" + (f" ({hdmap.city})" if hdmap.city else "")
        _check_extent(poses[rows], hd_box(hdmap, spec), where, "ground truth is")


def check_sd_coverage(
    poses: np.ndarray,
    store_keys: Sequence[str],
    stores: Mapping[str, str],
    load: Callable[[str], SDMap],
    spec: RasterSpec,
) -> None:
    """Per SD-map store: it covers at least one of the samples it serves (``store_keys[i]``: sample i's)."""
    keys = np.asarray(store_keys, dtype=object)
    for key, path in stores.items():
        rows = np.flatnonzero(keys == key)
        if len(rows):
            sdmap = load(path)
            where = f"the SD-map store {path}" + (f" ({sdmap.city})" if sdmap.city else "")
            _check_extent(poses[rows], sd_box(sdmap, spec), where, "SD priors are")
