"""What a training cache holds: :class:`CacheConfig` (raster spec, pose noise, chunk size, HD targets)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .. import settings
from ..errors import ConfigError
from ..grid import PoseNoise, RasterSpec, positive_int

#: samples per chunk file of a cache (``sdprior cache --chunk-size``)
DEFAULT_CHUNK_SIZE = 256


@dataclass(frozen=True)
class CacheConfig:
    """Configuration of a cache: the SD-prior :class:`~sdprior.grid.RasterSpec` (its grid and thickness
    are also those of the HD targets), the :class:`~sdprior.grid.PoseNoise` applied to the SD priors
    (never to the HD targets), samples per chunk, and which extra HD targets to store next to ``gt``.

    ``instances``: (3, H, W) instance ids per sample (uint16 on disk); ``directions``: HDMapNet direction
    masks, (``spec.n_direction_classes`` + 1, H, W) 0/1 planes (bit-packed on disk). Both need an HD map.
    """

    spec: RasterSpec = field(default_factory=RasterSpec)
    noise: PoseNoise = field(default_factory=PoseNoise)
    chunk_size: int = DEFAULT_CHUNK_SIZE
    instances: bool = False
    directions: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.spec, RasterSpec):
            raise ConfigError(f"spec must be a RasterSpec; got {type(self.spec).__name__}")
        if not isinstance(self.noise, PoseNoise):
            raise ConfigError(f"noise must be a PoseNoise; got {type(self.noise).__name__}")
        object.__setattr__(self, "chunk_size", positive_int("chunk_size", self.chunk_size))
        for name in ("instances", "directions"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be True or False; got {getattr(self, name)!r}")

    @classmethod
    def make(
        cls,
        range_m: Sequence[float] = settings.DEFAULT_RANGE_M,
        resolution: float = settings.DEFAULT_RESOLUTION_M,
        thickness_px: int | None = None,
        thickness_m: float | None = None,
        channels: str = settings.DEFAULT_CHANNELS,
        noise_xy_m: float = 0.0,
        noise_yaw_deg: float = 0.0,
        seed: int = 0,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        instances: bool = False,
        directions: bool = False,
        n_direction_classes: int = settings.N_DIRECTION_CLASSES,
        max_distance_m: float = settings.DEFAULT_MAX_DISTANCE_M,
    ) -> CacheConfig:
        """Config from plain values (those of :func:`sdprior.rasterize`); ``thickness_m`` wins over ``thickness_px``."""
        spec = RasterSpec.make(
            range_m, resolution, thickness_px, thickness_m, channels, n_direction_classes, max_distance_m
        )
        return cls(spec, PoseNoise(noise_xy_m, noise_yaw_deg, seed), chunk_size, instances, directions)

    @property
    def hd_targets(self) -> tuple[str, ...]:
        """The HD arrays of a cache built with an HD map: ``gt`` and the extra targets asked for."""
        return ("gt",) + (("instances",) if self.instances else ()) + (("directions",) if self.directions else ())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{"spec": spec.to_dict(), "noise": noise.to_dict(), "chunk_size", "instances", "directions"}``."""
        return {
            "spec": self.spec.to_dict(),
            "noise": self.noise.to_dict(),
            "chunk_size": self.chunk_size,
            "instances": self.instances,
            "directions": self.directions,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CacheConfig:
        """Inverse of :meth:`to_dict`."""
        return cls(
            RasterSpec.from_dict(data["spec"]),
            PoseNoise.from_dict(data["noise"]),
            data["chunk_size"],
            bool(data.get("instances", False)),
            bool(data.get("directions", False)),
        )
