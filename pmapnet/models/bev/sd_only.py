"""``sd-only``: a learned constant BEV map, so that the model must draw the HD map from the SD prior alone."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from .base import BEVSource, batch_size


class SDOnlyBEV(BEVSource):
    """A learned constant BEV map (C, H, W), identical for every sample: only the SD prior varies."""

    def __init__(self, channels: int, grid: EgoGrid) -> None:
        super().__init__(channels=channels, grid=grid)
        self.map = nn.Parameter(torch.empty(channels, *grid.shape))
        nn.init.trunc_normal_(self.map, std=0.02)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.map.unsqueeze(0).expand(batch_size(batch), -1, -1, -1)
