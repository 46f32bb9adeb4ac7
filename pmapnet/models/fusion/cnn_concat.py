"""``cnn-concat``: SD-CNN features concatenated to the BEV map (the paper's "CNN concat", whose exact
layers it does not give: this is our choice).

``conv_osm`` features (d_model at /downsample) are upsampled bilinearly to H × W and concatenated to the
BEV map (C + d_model channels). Fast variant: they are upsampled to H/2 only and enter the decoder's
stem through a 1×1 conv, added before its BN (as ``concat``'s fast variant).
"""

from __future__ import annotations

from torch import Tensor, cat, nn

from ...config import ModelConfig
from ..decoder import resize_to
from .base import Fusion
from .blocks import sd_encoder


class CNNConcatFusion(Fusion):
    """SD encoder features concatenated to the BEV map (reference), or entering the stem as a sum (fast)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        c, w, d = cfg.bev_channels, cfg.decoder_width, cfg.d_model
        self.decoder = self.make_decoder(c if self.fast else c + d)  # first: see Fusion.make_decoder
        self.sd_encoder = sd_encoder(cfg.sd_channels, cfg.sd_hidden, d, self.steps)
        if self.fast:
            self.sd_stem = nn.Conv2d(d, w, 1, bias=False)  # on the SD features upsampled to H/2
        self.finish_layout()

    def forward(self, bev: Tensor, sd: Tensor | None = None) -> list[Tensor]:
        bev, sd = self.inputs(bev, sd)
        size = bev.shape[-2:]
        if self.fast:
            half = ((size[0] + 1) // 2, (size[1] + 1) // 2)  # the stride-2 stem's output size
            return self.decoder(bev, extra=self.sd_stem(resize_to(self.sd_encoder(sd), half)))
        return self.decoder(cat([bev, resize_to(self.sd_encoder(sd), size)], dim=1))
