"""``concat``: the decoder on [BEV, SD raster] (C + C_sd channels; the paper's "simple concat").

Fast variant: the SD raster gets its own 3×3 stride-2 conv whose output is added to the decoder's stem
conv before its BN — the same function as a stem conv over [BEV, SD], without the concatenated
full-resolution tensor (the concatenation alone cost ~20 % of the forward when measured).
"""

from __future__ import annotations

from torch import Tensor, cat, nn

from ...config import ModelConfig
from .base import Fusion


class ConcatFusion(Fusion):
    """SD raster concatenated to the BEV map (reference), or entering the stem as a sum (fast)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        c, w = cfg.bev_channels, cfg.decoder_width
        if self.fast:
            self.decoder = self.make_decoder(c)  # first: see Fusion.make_decoder
            self.sd_stem = nn.Conv2d(cfg.sd_channels, w, 3, 2, 1, bias=False)
        else:
            self.decoder = self.make_decoder(c + cfg.sd_channels)
        self.finish_layout()

    def forward(self, bev: Tensor, sd: Tensor | None = None) -> list[Tensor]:
        bev, sd = self.inputs(bev, sd)
        if self.fast:
            return self.decoder(bev, extra=self.sd_stem(sd))
        return self.decoder(cat([bev, sd], dim=1))
