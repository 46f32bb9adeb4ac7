"""Plain keyword settings vs. :class:`~sdprior.grid.RasterSpec` / :class:`~sdprior.grid.EgoGrid` /
:class:`~sdprior.grid.PoseNoise` objects: the rasterisers accept either, never conflicting ones.

A plain keyword left at its default (from :mod:`sdprior.settings`), or equal to the object's value,
agrees with the object; any other value is a :class:`~sdprior.errors.ConfigError` naming the keyword.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from .. import settings
from ..errors import ConfigError
from ..grid import EgoGrid, PoseNoise, RasterSpec

#: default of each plain keyword (the signatures' defaults)
DEFAULTS: Mapping[str, object] = {
    "range_m": settings.DEFAULT_RANGE_M,
    "resolution": settings.DEFAULT_RESOLUTION_M,
    "thickness_px": settings.DEFAULT_THICKNESS_PX,
    "channels": settings.DEFAULT_CHANNELS,
    "n_direction_classes": settings.N_DIRECTION_CLASSES,
    "max_distance_m": settings.DEFAULT_MAX_DISTANCE_M,
    "noise_xy_m": 0.0,
    "noise_yaw_deg": 0.0,
    "seed": 0,
}


def _equal(a: object, b: object) -> bool:
    if isinstance(a, str) or isinstance(b, str) or a is None or b is None or isinstance(a, bool):
        return a == b
    try:
        return bool(np.array_equal(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)))
    except (TypeError, ValueError):
        return False


def check_agrees(what: str, plain: Mapping[str, object], chosen: Mapping[str, object]) -> None:
    """Every ``plain`` keyword is at its default or equals ``chosen[name]``; else :class:`ConfigError`."""
    for name, value in plain.items():
        if _equal(value, DEFAULTS[name]) or _equal(value, chosen[name]):
            continue
        raise ConfigError(
            f"{name}={value!r} conflicts with the {what} given ({name}={chosen[name]!r}); "
            f"set it in the {what} or as a keyword, not both"
        )


def check_thickness_m(what: str, grid: EgoGrid, thickness_m: float | None, thickness_px: int) -> None:
    """``thickness_m`` (metres), when given, must give the ``thickness_px`` of the object."""
    if thickness_m is not None and grid.thickness(None, thickness_m) != thickness_px:
        raise ConfigError(
            f"thickness_m={thickness_m!r} conflicts with the {what} given (thickness_px={thickness_px}); "
            f"set it in the {what} or as a keyword, not both"
        )


def resolve_spec(
    spec: RasterSpec | None,
    range_m: Sequence[float],
    resolution: float,
    thickness_px: int,
    thickness_m: float | None,
    channels: str,
    n_direction_classes: int,
    max_distance_m: float,
) -> RasterSpec:
    """``spec``, checked against the plain keywords, or a spec made from them."""
    if spec is None:
        return RasterSpec.make(
            range_m, resolution, thickness_px, thickness_m, channels, n_direction_classes, max_distance_m
        )
    if not isinstance(spec, RasterSpec):
        raise ConfigError(f"spec must be a RasterSpec; got {type(spec).__name__}")
    check_agrees(
        "spec",
        {
            "range_m": range_m,
            "resolution": resolution,
            "thickness_px": thickness_px,
            "channels": channels,
            "n_direction_classes": n_direction_classes,
            "max_distance_m": max_distance_m,
        },
        {
            "range_m": spec.grid.range_m,
            "resolution": spec.grid.resolution,
            "thickness_px": spec.thickness_px,
            "channels": spec.channels,
            "n_direction_classes": spec.n_direction_classes,
            "max_distance_m": spec.max_distance_m,
        },
    )
    check_thickness_m("spec", spec.grid, thickness_m, spec.thickness_px)
    return spec


def resolve_grid(grid: EgoGrid | None, range_m: Sequence[float], resolution: float) -> EgoGrid:
    """``grid``, checked against ``range_m`` / ``resolution``, or the grid they give."""
    if grid is None:
        return EgoGrid.make(range_m, resolution)
    if not isinstance(grid, EgoGrid):
        raise ConfigError(f"grid must be an EgoGrid; got {type(grid).__name__}")
    check_agrees(
        "grid", {"range_m": range_m, "resolution": resolution}, {"range_m": grid.range_m, "resolution": grid.resolution}
    )
    return grid


def resolve_noise(noise: PoseNoise | None, noise_xy_m: float, noise_yaw_deg: float, seed: int) -> PoseNoise:
    """``noise``, checked against the plain keywords, or the noise they give."""
    if noise is None:
        return PoseNoise(noise_xy_m, noise_yaw_deg, seed)
    if not isinstance(noise, PoseNoise):
        raise ConfigError(f"noise must be a PoseNoise; got {type(noise).__name__}")
    check_agrees(
        "noise",
        {"noise_xy_m": noise_xy_m, "noise_yaw_deg": noise_yaw_deg, "seed": seed},
        {"noise_xy_m": noise.xy_m, "noise_yaw_deg": noise.yaw_deg, "seed": noise.seed},
    )
    return noise
