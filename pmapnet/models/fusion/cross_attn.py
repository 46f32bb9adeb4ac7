"""``cross-attn``: BEV queries attend to SD tokens (P-MapNet's SD prior fusion).

Reference (P-MapNet's ``PMapNet_SD``): ``conv_bev`` (log2(downsample) k4 s2 convs C → C) → 1×1
``input_proj`` C → d_model; ``conv_osm`` on the SD raster to the same token grid;
:class:`~.blocks.SDCrossAttention`; ``conv_up`` (transposed convs d_model → C → C → C) back to H × W;
:class:`~pmapnet.models.decoder.ReferenceDecoder` (BevEncode). Like P-MapNet, no skip from the
full-resolution BEV: everything passes the token bottleneck. C = 192, C_sd = 1: 11,628,505 parameters,
P-MapNet's count.

SD polyline tokens (``model.sd_input``, :mod:`pmapnet.models.sd_tokens`): ``tokens`` replaces the SD
raster's conv encoder by the :class:`~pmapnet.models.sd_tokens.TokenEncoder` (no ``sd_encoder``): the BEV
queries attend to the polyline tokens, keyed at their own positions, with the padding masked, plus one
learned "no SD" key (``null_token``, at position 0) so that a sample whose tokens are all masked (no road
in the patch, SD dropout, ``--sd none``) still has a key to attend to. ``both`` keeps the raster encoder
and attends to the raster's grid keys and the polyline keys together.

Fast: the BEV tokens are taken from the decoder's stem output at H/2 (the first full-resolution C → C
conv of ``conv_bev`` disappears), ``conv_up`` returns to H/2 only (w channels) and is ADDED to the stem
features (a skip the reference lacks: the decoder also sees the BEV at H/2), then the decoder's trunk and
heads run as usual. It also drops the dropout on the attention probabilities by default
(``attn_dropout`` None → 0; residual and FFN dropout stay): on the CPU it forces PyTorch's math
attention kernel, which materialises the B × heads × N × N weights.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from ...config import ModelConfig
from ...errors import DataError
from ..decoder import FastDecoder, ReferenceDecoder, conv_bn_relu, resize_to
from ..sd_tokens import TOKEN_KEYS, TokenEncoder, token_vocab_sizes
from .base import Fusion
from .blocks import SDCrossAttention, down_stack, sd_encoder, up_stack


class CrossAttentionFusion(Fusion):
    """SD cross-attention on the token grid, then the decoder (see the module docstring)."""

    reads_tokens: ClassVar[bool] = True

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        c, w, d, steps = cfg.bev_channels, cfg.decoder_width, cfg.d_model, self.steps
        self.uses_raster = cfg.sd_input in ("raster", "both")
        self.decoder = self.make_decoder(c)  # first: see Fusion.make_decoder
        if self.uses_raster:
            self.sd_encoder = sd_encoder(cfg.sd_channels, cfg.sd_hidden, d, steps)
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
        if cfg.sd_input != "raster":
            self.token_encoder = TokenEncoder(
                d,
                token_vocab_sizes(cfg.token_vocab),
                layers=cfg.token_layers,
                heads=cfg.heads,
                ffn=cfg.ffn,
                dropout=cfg.dropout,
                attributes=cfg.token_attributes,
            )
            self.null_token = nn.Parameter(torch.zeros(1, 1, d))
        self.finish_layout()

    def forward(self, bev: Tensor, sd: Tensor | None = None, tokens: dict[str, Tensor] | None = None) -> list[Tensor]:
        if self.uses_raster:
            bev, sd = self.inputs(bev, sd)
        elif self.fast:
            bev = bev.contiguous(memory_format=torch.channels_last)
        size = bev.shape[-2:]
        sd_tokens = self.sd_encoder(sd) if self.uses_raster else None
        if isinstance(self.decoder, ReferenceDecoder):
            q = self.input_proj(self.bev_encoder(bev))
            return self.decoder(resize_to(self.up(self._attend(q, sd_tokens, tokens)), size))
        decoder: FastDecoder = self.decoder
        stem = decoder.stem(bev)
        q = self.input_proj(self.bev_encoder(stem))
        fused = self._attend(q, sd_tokens, tokens)
        return decoder.from_stem(stem + resize_to(self.up(fused), stem.shape[-2:]), size)

    def _attend(self, q: Tensor, sd_tokens: Tensor | None, tokens: dict[str, Tensor] | None) -> Tensor:
        raster = resize_to(sd_tokens, q.shape[-2:]) if sd_tokens is not None else None
        if self.cfg.sd_input == "raster":
            return self.attention(q, raster)
        if tokens is None or any(k not in tokens for k in TOKEN_KEYS):
            raise DataError(f"model.sd_input {self.cfg.sd_input!r} needs the SD tokens ({', '.join(TOKEN_KEYS)})")
        if self.range_m is None:
            raise DataError("the fusion was not given its grid (PMapNet sets it): polyline tokens need the patch size")
        feats, pos = self.token_encoder(tokens["sd_points"], tokens["sd_attributes"], tokens["sd_mask"], self.range_m)
        b = feats.shape[0]
        feats = torch.cat([self.null_token.expand(b, -1, -1), feats], dim=1).to(q.dtype)
        pos = torch.cat([pos.new_zeros((b, 1, pos.shape[-1])), pos], dim=1).to(q.dtype)
        pad = torch.cat([tokens["sd_mask"].new_ones((b, 1)), tokens["sd_mask"]], dim=1).logical_not()
        return self.attention(q, raster, feats, pos, pad)
