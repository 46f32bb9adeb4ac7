"""Combined BEV sources, P-MapNet's C+L: ``bev_source = "lidar+observed"`` concatenates the BEV maps of
its parts along the channels, in the order named.

Each part is any BEV source — a built-in or a user's plug-in (``lidar+my_mod:MyBEV``) — built as it would
be alone (its ``from_config``) with its share of ``model.bev_channels``: ``model.bev_split`` when set,
else each ``lidar`` part takes ``model.lidar.channels`` (128, as P-MapNet) and the other parts share the
rest equally (:meth:`pmapnet.config.ModelConfig.bev_parts`; ``bev_channels`` 192 → lidar 128 +
observed 64, P-MapNet's C+L with the SIMULATED camera of ``observed`` standing in for its camera
branch). The combination requires what any part requires, passes each part the epoch, and merges the
parts' extras (``observation`` of ``observed``...).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from ...config import ModelConfig
from ...errors import PluginError
from .base import BEVSource, batch_size, check_bev


class CombinedBEV(BEVSource):
    """The channel concatenation of ``parts`` (BEV sources on the same grid); C = the sum of theirs."""

    #: the part classes of a combination class made by :func:`combined_class` (requires = their union)
    part_classes: ClassVar[tuple[type[BEVSource], ...]] = ()

    def __init__(self, parts: list[BEVSource], grid: EgoGrid) -> None:
        super().__init__(channels=sum(p.channels for p in parts), grid=grid)
        self.parts = nn.ModuleList(parts)

    @classmethod
    def from_config(cls, cfg: ModelConfig, grid: EgoGrid) -> CombinedBEV:
        """Each part of ``cfg.bev_source`` built by its own ``from_config`` with its channel share."""
        split = cfg.bev_parts()
        parts: list[BEVSource] = []
        for part_cls, (name, channels) in zip(cls.part_classes, split):
            part_cfg = cfg.replace(bev_source=name, bev_channels=channels, bev_split=())
            try:
                part = part_cls.from_config(part_cfg, grid)
            except TypeError as exc:
                raise PluginError(f"BEV source {name!r} cannot be built with channels={channels} ({exc})") from None
            parts.append(part)
        return cls(parts, grid)

    def set_epoch(self, epoch: int) -> None:
        for part in self.parts:
            part.set_epoch(epoch)  # type: ignore[operator]

    def forward_with_extras(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        maps: list[Tensor] = []
        extras: dict[str, Tensor] = {}
        b = batch_size(batch)
        for part in self.parts:
            bev, more = part.forward_with_extras(batch)  # type: ignore[operator]
            check_bev(part, bev, b, part.channels, tuple(self.grid.shape))  # type: ignore[arg-type]
            maps.append(bev)
            extras.update(more)
        return torch.cat(maps, dim=1), extras

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.forward_with_extras(batch)[0]


def combined_class(name: str, classes: tuple[type[BEVSource], ...]) -> type[CombinedBEV]:
    """A :class:`CombinedBEV` subclass for the parts ``classes`` of ``name`` (``requires``: their union,
    in order), so the data loader knows what to provide before the model is built."""
    requires: list[str] = []
    for part in classes:
        requires += [key for key in part.requires if key not in requires]
    attrs = {"requires": tuple(requires), "part_classes": classes, "__module__": __name__}
    return type(f"CombinedBEV[{name}]", (CombinedBEV,), attrs)
