"""``none``: the decoder on the BEV map alone (HDMapNet; the paper's "no SD" row)."""

from __future__ import annotations

from typing import ClassVar

from torch import Tensor

from ...config import ModelConfig
from .base import Fusion


class NoFusion(Fusion):
    """No SD input: ``decoder(bev)``."""

    uses_sd: ClassVar[bool] = False

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.decoder = self.make_decoder(cfg.bev_channels)
        self.finish_layout()

    def forward(self, bev: Tensor, sd: Tensor | None = None) -> list[Tensor]:
        bev, _ = self.inputs(bev, None)
        return self.decoder(bev)
