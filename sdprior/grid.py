"""The ego grid and the raster vocabulary shared by every module: :class:`EgoGrid`, :class:`RasterSpec`,
:class:`PoseNoise`.

An ego patch of length X (forward, ego +x) and width Y (lateral, ego +y = left) at resolution r
(metres per pixel) is an array of shape (H, W) = (Y/r, X/r) (the HDMapNet/P-MapNet layout). Continuous
pixel coordinates are ``column = (x + X/2) / r`` and ``row = (y + Y/2) / r``; pixel (row i, column j)
covers columns [j, j+1) and rows [i, i+1), so its centre is at ego
``x = (j + 0.5)·r - X/2``, ``y = (i + 0.5)·r - Y/2``. Column grows forward, row grows to the left, and
the ego vehicle sits at the centre of the array. This rule is written here only.

Defaults (range, resolution, thickness, channel mode, direction classes) live in :mod:`sdprior.settings`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import settings
from .errors import ConfigError, ShapeMismatchError

#: largest patch accepted (pixels per plane): 16,384 x 16,384
MAX_PATCH_PIXELS = 1 << 28


def positive_int(name: str, value: object) -> int:
    """``value`` as a positive whole number, else :class:`ConfigError` naming ``name``."""
    number = _int(value)
    if number is None or number < 1:
        raise ConfigError(f"{name} must be a positive integer; got {value!r}")
    return number


def non_negative_int(name: str, value: object) -> int:
    """``value`` as a whole number >= 0, else :class:`ConfigError` naming ``name``."""
    number = _int(value)
    if number is None or number < 0:
        raise ConfigError(f"{name} must be a non-negative integer; got {value!r}")
    return number


def positive_float(name: str, value: object) -> float:
    """``value`` as a positive finite number, else :class:`ConfigError` naming ``name``."""
    number = _float(value)
    if not (math.isfinite(number) and number > 0):
        raise ConfigError(f"{name} must be a positive number; got {value!r}")
    return number


def non_negative_float(name: str, value: object) -> float:
    """``value`` as a finite number >= 0, else :class:`ConfigError` naming ``name``."""
    number = _float(value)
    if not (math.isfinite(number) and number >= 0):
        raise ConfigError(f"{name} must be a non-negative number; got {value!r}")
    return number


def _int(value: object) -> int | None:
    """``value`` as an int when it is a whole number (not a bool), else None."""
    if isinstance(value, bool):
        return None
    try:
        number = int(value)  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        return None
    return number if number == value else None


def _float(value: object) -> float:
    if isinstance(value, bool):
        return math.nan
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


@dataclass(frozen=True)
class EgoGrid:
    """Ego patch of ``range_x`` × ``range_y`` metres (forward × lateral) at ``resolution`` metres/pixel.

    Validated on construction (positive finite values, a whole number of pixels each way, at most
    :data:`MAX_PATCH_PIXELS`); errors are :class:`~sdprior.errors.ConfigError` naming ``range_m`` /
    ``resolution``.
    """

    range_x: float = settings.DEFAULT_RANGE_M[0]
    range_y: float = settings.DEFAULT_RANGE_M[1]
    resolution: float = settings.DEFAULT_RESOLUTION_M

    def __post_init__(self) -> None:
        values = (_float(self.range_x), _float(self.range_y), _float(self.resolution))
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ConfigError(
                f"range_m and resolution must be positive numbers (metres); got range_m=({self.range_x!r}, "
                f"{self.range_y!r}), resolution={self.resolution!r}"
            )
        range_x, range_y, resolution = values
        object.__setattr__(self, "range_x", range_x)
        object.__setattr__(self, "range_y", range_y)
        object.__setattr__(self, "resolution", resolution)
        if (range_x / resolution) * (range_y / resolution) > MAX_PATCH_PIXELS:
            raise ConfigError(
                f"a {range_x:g} x {range_y:g} m patch at {resolution:g} m is {range_x / resolution:.0f} x "
                f"{range_y / resolution:.0f} pixels, more than {MAX_PATCH_PIXELS:,}; use a coarser resolution "
                "or a smaller range_m"
            )
        for name, value in (("forward", range_x), ("lateral", range_y)):
            pixels = value / resolution
            if abs(pixels - round(pixels)) > 1e-6:
                raise ConfigError(
                    f"range_m: {name} range {value:g} m is not a whole number of {resolution:g} m pixels "
                    f"({pixels:.6g}); choose a range that is a multiple of the resolution"
                )

    @classmethod
    def make(
        cls,
        range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
        resolution: float = settings.DEFAULT_RESOLUTION_M,
    ) -> EgoGrid:
        """Grid of ``range_m=(X, Y)`` metres (forward, lateral) at ``resolution`` metres/pixel."""
        if isinstance(range_m, EgoGrid):
            return range_m
        try:
            range_x, range_y = (float(v) for v in range_m)
        except (TypeError, ValueError):
            raise ConfigError(f"range_m must be two numbers (forward, lateral metres); got {range_m!r}") from None
        return cls(range_x, range_y, _float(resolution))

    @classmethod
    def from_shape(
        cls, shape_hw: Sequence[int], range_m: Sequence[float] | None = None, resolution: float | None = None
    ) -> EgoGrid:
        """Grid of a raster of ``shape_hw = (H, W)`` pixels, given its range or its resolution (or both, checked).

        With only ``range_m`` the resolution is X / W (it must equal Y / H); with only ``resolution`` the
        range is (W·r, H·r). Disagreement raises :class:`~sdprior.errors.ShapeMismatchError`.
        """
        h, w = (int(v) for v in shape_hw[-2:])
        if range_m is None and resolution is None:
            raise ConfigError("range_m or resolution is needed to place a raster on the ego grid")
        if range_m is None:
            r = positive_float("resolution", resolution)
            return cls(w * r, h * r, r)
        try:
            range_x, range_y = (float(v) for v in range_m)
        except (TypeError, ValueError):
            raise ConfigError(f"range_m must be two numbers (forward, lateral metres); got {range_m!r}") from None
        r = range_x / max(w, 1) if resolution is None else positive_float("resolution", resolution)
        # the raster must cover the range at that resolution: a shape question before any grid rule
        if not (math.isclose(w * r, range_x, rel_tol=1e-6) and math.isclose(h * r, range_y, rel_tol=1e-6)):
            raise ShapeMismatchError(
                f"a {h}x{w} px raster at {r:g} m/px covers {w * r:g}x{h * r:g} m, not the "
                f"{range_x:g}x{range_y:g} m range given; check range and resolution"
            )
        return cls(range_x, range_y, r)

    @property
    def range_m(self) -> tuple[float, float]:
        """(X forward, Y lateral) metres."""
        return self.range_x, self.range_y

    @property
    def width(self) -> int:
        """W: number of columns (forward direction)."""
        return int(round(self.range_x / self.resolution))

    @property
    def height(self) -> int:
        """H: number of rows (lateral direction)."""
        return int(round(self.range_y / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return self.height, self.width

    @property
    def half_diagonal(self) -> float:
        """Half the patch diagonal, metres: the farthest a patch pixel lies from the ego position."""
        return 0.5 * math.hypot(self.range_x, self.range_y)

    def ego_to_pixel(self, xy: Any) -> np.ndarray:
        """Continuous pixel coordinates (..., 2) = (column, row) of ego points (..., 2) = (x fwd, y left) m."""
        xy = np.asarray(xy, dtype=np.float64)
        out = np.empty_like(xy)
        out[..., 0] = (xy[..., 0] + 0.5 * self.range_x) / self.resolution
        out[..., 1] = (xy[..., 1] + 0.5 * self.range_y) / self.resolution
        return out

    def pixel_to_ego(self, rows: Any, cols: Any) -> np.ndarray:
        """Ego metres (..., 2) = (x forward, y left) of the centres of pixels (row i, column j)."""
        x = (np.asarray(cols, dtype=np.float64) + 0.5) * self.resolution - 0.5 * self.range_x
        y = (np.asarray(rows, dtype=np.float64) + 0.5) * self.resolution - 0.5 * self.range_y
        return np.stack([x, y], axis=-1)

    def column_x(self) -> np.ndarray:
        """Ego x (metres, forward) of each column's pixel centre, (W,)."""
        return (np.arange(self.width) + 0.5) * self.resolution - 0.5 * self.range_x

    def row_y(self) -> np.ndarray:
        """Ego y (metres, left) of each row's pixel centre, (H,)."""
        return (np.arange(self.height) + 0.5) * self.resolution - 0.5 * self.range_y

    def thickness(self, thickness_px: int | None = None, thickness_m: float | None = None) -> int:
        """Line thickness in whole pixels from ``thickness_px`` or (taking precedence) ``thickness_m``.

        ``thickness_m`` metres become ``max(1, round(thickness_m / resolution))`` pixels; with neither,
        :data:`~sdprior.settings.DEFAULT_THICKNESS_PX`. A line may not be thicker than the patch.
        """
        if thickness_m is not None:
            pixels = max(1, round(positive_float("thickness_m", thickness_m) / self.resolution))
        else:
            pixels = positive_int(
                "thickness_px", settings.DEFAULT_THICKNESS_PX if thickness_px is None else thickness_px
            )
        if pixels > max(self.width, self.height):
            raise ConfigError(f"line thickness {pixels} px exceeds the patch ({self.height} x {self.width} px)")
        return int(pixels)

    def to_dict(self) -> dict[str, Any]:
        """``{"range_m": [X, Y], "resolution": r}`` (JSON-ready)."""
        return {"range_m": [self.range_x, self.range_y], "resolution": self.resolution}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EgoGrid:
        """Inverse of :meth:`to_dict`."""
        return cls.make(data["range_m"], data["resolution"])


@dataclass(frozen=True)
class RasterSpec:
    """What an SD-prior raster is: the grid, the line thickness (pixels) and the channel mode.

    ``channels`` is one of :data:`~sdprior.settings.CHANNEL_MODES`; ``n_direction_classes`` is used by
    the ``direction`` mode, ``max_distance_m`` by the ``distance`` mode (see :func:`sdprior.rasterize`).
    """

    grid: EgoGrid = field(default_factory=EgoGrid)
    thickness_px: int = settings.DEFAULT_THICKNESS_PX
    channels: str = settings.DEFAULT_CHANNELS
    n_direction_classes: int = settings.N_DIRECTION_CLASSES
    max_distance_m: float = settings.DEFAULT_MAX_DISTANCE_M

    def __post_init__(self) -> None:
        if not isinstance(self.grid, EgoGrid):
            raise ConfigError(f"grid must be an EgoGrid; got {type(self.grid).__name__}")
        object.__setattr__(self, "thickness_px", self.grid.thickness(self.thickness_px))
        if self.channels not in settings.CHANNEL_MODES:
            raise ConfigError(
                f"channels: unknown mode {self.channels!r}; use one of: {', '.join(settings.CHANNEL_MODES)}"
            )
        object.__setattr__(self, "n_direction_classes", positive_int("n_direction_classes", self.n_direction_classes))
        object.__setattr__(self, "max_distance_m", positive_float("max_distance_m", self.max_distance_m))

    @classmethod
    def make(
        cls,
        range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
        resolution: float = settings.DEFAULT_RESOLUTION_M,
        thickness_px: int | None = None,
        thickness_m: float | None = None,
        channels: str = settings.DEFAULT_CHANNELS,
        n_direction_classes: int = settings.N_DIRECTION_CLASSES,
        max_distance_m: float = settings.DEFAULT_MAX_DISTANCE_M,
    ) -> RasterSpec:
        """Spec from plain values; ``thickness_m`` (metres) takes precedence over ``thickness_px``."""
        grid = EgoGrid.make(range_m, resolution)
        return cls(grid, grid.thickness(thickness_px, thickness_m), channels, n_direction_classes, max_distance_m)

    @property
    def n_channels(self) -> int:
        """C: planes of a raster of this spec."""
        from .osm.categories import CATEGORIES

        return {"skeleton": 1, "category": len(CATEGORIES), "direction": self.n_direction_classes, "distance": 1}[
            self.channels
        ]

    @property
    def dtype(self) -> np.dtype:
        """uint8, or float32 for the ``distance`` mode."""
        return np.dtype(np.float32 if self.channels == "distance" else np.uint8)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (grid fields inlined)."""
        return {
            **self.grid.to_dict(),
            "thickness_px": self.thickness_px,
            "channels": self.channels,
            "n_direction_classes": self.n_direction_classes,
            "max_distance_m": self.max_distance_m,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RasterSpec:
        """Inverse of :meth:`to_dict` (missing optional keys take their defaults)."""
        return cls(
            EgoGrid.from_dict(data),
            data.get("thickness_px", settings.DEFAULT_THICKNESS_PX),
            data.get("channels", settings.DEFAULT_CHANNELS),
            data.get("n_direction_classes", settings.N_DIRECTION_CLASSES),
            data.get("max_distance_m", settings.DEFAULT_MAX_DISTANCE_M),
        )


@dataclass(frozen=True)
class PoseNoise:
    """Seeded misalignment noise: ego-frame offset of std ``xy_m`` metres and yaw of std ``yaw_deg`` degrees.

    Simulates GPS error and OSM misregistration. Sample ``i`` draws three standard normals from
    ``np.random.default_rng([seed, i])`` (so its noise depends only on the seed and its global index,
    never on its batch) and scales them by (xy_m, xy_m, yaw_deg): dx, dy isotropic in the ego frame.
    """

    xy_m: float = 0.0
    yaw_deg: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "xy_m", non_negative_float("noise_xy_m", self.xy_m))
        object.__setattr__(self, "yaw_deg", non_negative_float("noise_yaw_deg", self.yaw_deg))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer; got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def is_zero(self) -> bool:
        """True when no pose is moved."""
        return self.xy_m == 0 and self.yaw_deg == 0

    def offsets(self, sample_indices: Any) -> np.ndarray:
        """(n, 3) noise of the samples with these global indices: dx, dy (metres, ego frame), dyaw (degrees)."""
        indices = np.asarray(sample_indices, dtype=np.int64).reshape(-1)
        noise = np.zeros((len(indices), 3))
        if self.is_zero:
            return noise
        for row, index in enumerate(indices.tolist()):
            noise[row] = np.random.default_rng([self.seed, index]).standard_normal(3)
        return noise * np.array([self.xy_m, self.xy_m, self.yaw_deg])

    def apply(self, poses: np.ndarray, sample_indices: Any) -> np.ndarray:
        """(N, 3) city-frame poses moved by their ego-frame offsets and turned by their yaw offsets."""
        poses = np.asarray(poses, dtype=np.float64)
        if self.is_zero:
            return poses.copy()
        noise = self.offsets(sample_indices)
        yaw = np.radians(poses[:, 2])
        cos, sin = np.cos(yaw), np.sin(yaw)
        out = poses.copy()
        out[:, 0] += cos * noise[:, 0] - sin * noise[:, 1]
        out[:, 1] += sin * noise[:, 0] + cos * noise[:, 1]
        out[:, 2] += noise[:, 2]
        return out

    def to_dict(self) -> dict[str, Any]:
        """``{"xy_m", "yaw_deg", "seed"}``."""
        return {"xy_m": self.xy_m, "yaw_deg": self.yaw_deg, "seed": self.seed}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PoseNoise:
        """Inverse of :meth:`to_dict`."""
        return cls(data.get("xy_m", 0.0), data.get("yaw_deg", 0.0), data.get("seed", 0))
