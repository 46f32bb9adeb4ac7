"""``cross-attn``: BEV queries attend to SD tokens (P-MapNet's SD prior fusion).

Reference (P-MapNet's ``PMapNet_SD``): ``conv_bev`` (log2(downsample) k4 s2 convs C → C) → 1×1
``input_proj`` C → d_model; ``conv_osm`` on the SD raster to the same token grid;
:class:`~.blocks.SDCrossAttention`; ``conv_up`` (transposed convs d_model → C → C → C) back to H × W;
:class:`~pmapnet.models.decoder.ReferenceDecoder` (BevEncode). Like P-MapNet, no skip from the
full-resolution BEV: everything passes the token bottleneck. C = 192, C_sd = 1: 11,628,505 parameters,
P-MapNet's count.

Fast: the BEV tokens are taken from the decoder's stem output at H/2 (the first full-resolution C → C
conv of ``conv_bev`` disappears), ``conv_up`` returns to H/2 only (w channels) and is ADDED to the stem
features (a skip the reference lacks: the decoder also sees the BEV at H/2), then the decoder's trunk and
heads run as usual. It also drops the dropout on the attention probabilities by default
(``attn_dropout`` None → 0; residual and FFN dropout stay): on the CPU it forces PyTorch's math
attention kernel, which materialises the B × heads × N × N weights.
"""

from __future__ import annotations

from torch import Tensor, nn

from ...config import ModelConfig
from ..decoder import FastDecoder, ReferenceDecoder, conv_bn_relu, resize_to
from .base import Fusion
from .blocks import SDCrossAttention, down_stack, sd_encoder, up_stack


class CrossAttentionFusion(Fusion):
    """SD cross-attention on the token grid, then the decoder (see the module docstring)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        c, w, d, steps = cfg.bev_channels, cfg.decoder_width, cfg.d_model, self.steps
        self.sd_encoder = sd_encoder(cfg.sd_channels, cfg.sd_hidden, d, steps)
        self.decoder = self.make_decoder(c)
        attn_dropout = cfg.attn_dropout if cfg.attn_dropout is not None else (0.0 if self.fast else cfg.dropout)
        self.attention = SDCrossAttention(d, cfg.heads, cfg.ffn, cfg.layers, cfg.dropout, attn_dropout)
        self.up: nn.Module
        if not self.fast:
            self.bev_encoder = down_stack(c, [c] * steps)  # conv_bev
            self.input_proj = nn.Conv2d(c, d, 1)
            self.up = up_stack(d, [c] * steps)  # conv_up
        else:
            tokens = 2 * w if steps > 1 else w
            self.bev_encoder = down_stack(w, [tokens] * (steps - 1))  # after the shared stride-2 stem
            self.input_proj = nn.Conv2d(tokens, d, 1)
            self.up = up_stack(d, [tokens] * (steps - 2) + [w]) if steps > 1 else conv_bn_relu(d, w, 1)
        self.finish_layout()

    def forward(self, bev: Tensor, sd: Tensor | None = None) -> list[Tensor]:
        bev, sd = self.inputs(bev, sd)
        size = bev.shape[-2:]
        sd_tokens = self.sd_encoder(sd)
        if isinstance(self.decoder, ReferenceDecoder):
            q = self.input_proj(self.bev_encoder(bev))
            fused = self.attention(q, resize_to(sd_tokens, q.shape[-2:]))
            return self.decoder(resize_to(self.up(fused), size))
        decoder: FastDecoder = self.decoder
        stem = decoder.stem(bev)
        q = self.input_proj(self.bev_encoder(stem))
        fused = self.attention(q, resize_to(sd_tokens, q.shape[-2:]))
        return decoder.from_stem(stem + resize_to(self.up(fused), stem.shape[-2:]), size)
