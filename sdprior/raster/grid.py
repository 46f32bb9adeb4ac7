"""The ego patch grid: metres <-> pixels, following the HDMapNet/P-MapNet raster layout.

An ego patch of length X (forward, ego +x) and width Y (lateral, ego +y = left) at resolution r
(metres per pixel) is an array of shape (H, W) = (Y/r, X/r). Pixel (row i, column j) covers ego
x in [j·r - X/2, (j+1)·r - X/2) and y in [i·r - Y/2, (i+1)·r - Y/2): column grows forward, row grows
to the left, and the ego vehicle sits at the centre of the array.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import RasterConfigError

#: fixed-point fraction bits given to OpenCV's drawing functions (``shift``): 1/256 pixel
SHIFT = 8

#: largest patch accepted (pixels per plane): 16,384 x 16,384
MAX_PATCH_PIXELS = 1 << 28


@dataclass(frozen=True)
class PatchGrid:
    """Ego patch of ``range_x`` × ``range_y`` metres (forward × lateral) at ``resolution`` m/pixel."""

    range_x: float
    range_y: float
    resolution: float

    @classmethod
    def make(cls, range_m: Sequence[float], resolution: float) -> PatchGrid:
        """Validate ``range_m=(X, Y)`` (metres) and ``resolution`` (metres/pixel)."""
        try:
            range_x, range_y = (float(v) for v in range_m)
            resolution = float(resolution)
        except (TypeError, ValueError):
            raise RasterConfigError(
                f"range_m must be two numbers (forward, lateral metres) and resolution a number; got {range_m!r}, {resolution!r}"
            ) from None
        if not all(math.isfinite(v) and v > 0 for v in (range_x, range_y, resolution)):
            raise RasterConfigError(
                f"range_m and resolution must be positive and finite; got range_m={range_m!r}, resolution={resolution!r}"
            )
        grid = cls(range_x, range_y, resolution)
        if (range_x / resolution) * (range_y / resolution) > MAX_PATCH_PIXELS:
            raise RasterConfigError(
                f"a {range_x:g} x {range_y:g} m patch at {resolution:g} m is {range_x / resolution:.0f} x "
                f"{range_y / resolution:.0f} pixels, more than {MAX_PATCH_PIXELS:,}; use a coarser --res or a smaller --range"
            )
        for name, value in (("forward", range_x), ("lateral", range_y)):
            pixels = value / resolution
            if abs(pixels - round(pixels)) > 1e-6:
                raise RasterConfigError(
                    f"{name} range {value:g} m is not a whole number of {resolution:g} m pixels ({pixels:.6g}); "
                    "choose a range that is a multiple of the resolution"
                )
        return grid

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
        """(H, W)."""
        return self.height, self.width

    @property
    def half_diagonal(self) -> float:
        """Half the patch diagonal, metres: the farthest a patch pixel lies from the ego position."""
        return 0.5 * math.hypot(self.range_x, self.range_y)

    def thickness(self, thickness_px: int | None, thickness_m: float | None) -> int:
        """Line thickness in whole pixels from ``thickness_px`` or (taking precedence) ``thickness_m``.

        ``thickness_m`` metres become ``max(1, round(thickness_m / resolution))`` pixels. A line may not be
        thicker than the patch is wide (OpenCV's own limit is 32,767 px).
        """
        if thickness_m is not None:
            pixels = max(1, round(positive_float("thickness_m (metres)", thickness_m) / self.resolution))
        else:
            pixels = positive_int("thickness_px", thickness_px)
        limit = max(self.width, self.height)
        if pixels > limit:
            raise RasterConfigError(f"line thickness {pixels} px exceeds the patch ({self.height} x {self.width} px)")
        return int(pixels)


def positive_int(name: str, value: object) -> int:
    """``value`` as a positive whole number, else :class:`RasterConfigError` naming ``name``."""
    try:
        ok = not isinstance(value, bool) and int(value) == value and int(value) >= 1  # type: ignore[call-overload]
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise RasterConfigError(f"{name} must be a positive integer; got {value!r}")
    return int(value)  # type: ignore[call-overload]


def positive_float(name: str, value: object) -> float:
    """``value`` as a positive finite number, else :class:`RasterConfigError` naming ``name``."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = math.nan
    if not (math.isfinite(number) and number > 0):
        raise RasterConfigError(f"{name} must be a positive number; got {value!r}")
    return number
