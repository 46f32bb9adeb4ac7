"""BEV sources (:class:`BEVSource`): the built-ins of :data:`pmapnet.registry.BEV_SOURCES` and
:func:`make_bev_source`, which builds a built-in or a plug-in (``module:Class``) from a model config.

- ``cached`` (:mod:`.cached`): precomputed BEV features, ``batch["bev"]``;
- ``sd-only`` (:mod:`.sd_only`): a learned constant map (the SD prior alone);
- ``observed`` (:mod:`.simulated`): a SIMULATION of onboard perception from the ground truth;
- ``lidar`` (:mod:`.pointpillars`): PointPillars on LiDAR points (P-MapNet's LiDAR branch);
- ``camera`` (:mod:`.camera`): EfficientNet-B0 + view MLPs + ground projection (P-MapNet's camera branch);
- several joined by ``+`` (:mod:`.combined`): ``lidar+observed``, ``camera+lidar``, their channels concatenated.
"""

from __future__ import annotations

from torch import nn

from sdprior.grid import EgoGrid

from ... import registry
from ...config import ModelConfig
from ...errors import PluginError
from .base import BEVSource, batch_size, check_bev, sample_index
from .cached import CachedBEV
from .combined import CombinedBEV, combined_class
from .sd_only import SDOnlyBEV
from .simulated import SimulatedObservation


def bev_source_class(name: str, search: tuple[str, ...] = ()) -> type[BEVSource]:
    """The :class:`BEVSource` subclass ``name`` refers to (built-in name or ``module:Class``; a plug-in's
    module is also looked for in the directories ``search``, see :func:`pmapnet.registry.resolve`); a
    combination ``a+b`` gives a :class:`CombinedBEV` subclass whose ``requires`` is its parts' union."""
    parts = registry.bev_parts(name)
    if len(parts) > 1:
        return combined_class(name, tuple(bev_source_class(part, search) for part in parts))
    cls = registry.resolve(registry.BEV_SOURCES, name, search)
    if not (isinstance(cls, type) and issubclass(cls, BEVSource)):
        raise PluginError(f"BEV source {name!r} is not a subclass of pmapnet.BEVSource")
    return cls


def make_bev_source(cfg: ModelConfig, grid: EgoGrid) -> BEVSource:
    """The BEV source named by ``cfg.bev_source`` on ``grid`` (one-line PluginError when it cannot be built)."""
    cls = bev_source_class(cfg.bev_source)
    try:
        source = cls.from_config(cfg, grid)
    except TypeError as exc:
        raise PluginError(
            f"BEV source {cfg.bev_source!r} cannot be built with channels={cfg.bev_channels}, grid=EgoGrid(...) ({exc})"
        ) from None
    return source


def init_pretrained(model: nn.Module) -> None:
    """A fresh run's start: every BEV source (or part of one) in ``model`` with an ``init_pretrained()``
    method loads its weights file (the camera trunk's ``model.camera.weights``) or warns that it starts
    from random weights. Resumed and loaded runs skip this: their checkpoint holds the weights."""
    for module in model.modules():
        hook = getattr(module, "init_pretrained", None)
        if callable(hook):
            hook()


__all__ = [
    "BEVSource",
    "CachedBEV",
    "CombinedBEV",
    "SDOnlyBEV",
    "SimulatedObservation",
    "batch_size",
    "bev_source_class",
    "check_bev",
    "init_pretrained",
    "make_bev_source",
    "sample_index",
]
