"""The building blocks of the SD fusions, as P-MapNet's ``PMapNet_SD`` builds them (MODEL_REFERENCE.md, "SD prior model").

- :func:`down_stack` / :func:`up_stack`: k4 s2 p1 (transposed) conv stacks, ReLU between, the last conv
  without bias + BN + ReLU. P-MapNet: ``conv_bev`` = 3 convs C → C → C (/8), ``conv_osm`` = C_sd → 32 → 64 →
  64 (/8), ``conv_up`` = 64 → C → C → C (×8).
- :class:`SineEmbedding`: DETR's ``PositionEmbeddingSine`` (normalised, scale 2π, T = 10000), d_model/2
  features per axis, y first.
- :class:`SDCrossAttention`: ``layers`` × [self-attention on the BEV queries (q = k = bev + pos, v = bev),
  cross-attention to the SD tokens (q = bev + pos, k = sd + pos, v = sd), FFN], each followed by add +
  LayerNorm (post-norm), then a final LayerNorm; xavier-uniform init. As P-MapNet's code (the paper
  shows cross-attention only, without the self-attention and FFN: we follow the code). The same
  position embedding is added to queries and SD keys, none to values (code; paper item 8).

Paper vs code on the token grid: the paper writes d = 4 (50 × 25 tokens at 120 × 60 m); P-MapNet's code
takes the 200 × 400 fused BEV down by 8 (25 × 50 tokens). We follow the code (``downsample = 8``), and
``downsample`` selects the paper's other factors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def _stack(conv: type[nn.Conv2d] | type[nn.ConvTranspose2d], c_in: int, widths: Sequence[int]) -> nn.Sequential:
    """``conv`` k4 s2 p1 per width (ReLU between); the last without bias + BN + ReLU."""
    layers: list[nn.Module] = []
    for i, c_out in enumerate(widths):
        last = i == len(widths) - 1
        layers.append(conv(c_in, c_out, 4, 2, 1, bias=not last))
        if last:
            layers.append(nn.BatchNorm2d(c_out))
        layers.append(nn.ReLU(inplace=True))
        c_in = c_out
    return nn.Sequential(*layers)


def down_stack(c_in: int, widths: Sequence[int]) -> nn.Sequential:
    """Conv k4 s2 p1 per width (ReLU between); the last without bias + BN + ReLU. Divides H, W by 2**len."""
    return _stack(nn.Conv2d, c_in, widths)


def up_stack(c_in: int, widths: Sequence[int]) -> nn.Sequential:
    """ConvTranspose k4 s2 p1 per width (ReLU between); the last without bias + BN + ReLU. ×2**len."""
    return _stack(nn.ConvTranspose2d, c_in, widths)


def sd_encoder(sd_channels: int, hidden: int, d_model: int, steps: int) -> nn.Sequential:
    """P-MapNet's ``conv_osm``: C_sd → hidden → d_model → ... → d_model, ``steps`` k4 s2 convs."""
    widths = [hidden] + [d_model] * (steps - 1) if steps > 1 else [d_model]
    return down_stack(sd_channels, widths)


class SineEmbedding(nn.Module):
    """DETR's normalised sine position embedding on an (h, w) grid: (1, 2·n_feats, h, w), y features first."""

    def __init__(self, n_feats: int, temperature: float = 10000.0, scale: float = 2 * math.pi) -> None:
        super().__init__()
        self.n_feats = n_feats
        self.temperature = temperature
        self.scale = scale

    def forward(self, h: int, w: int, device: torch.device | None = None) -> Tensor:
        eps = 1e-6
        y = torch.arange(1, h + 1, dtype=torch.float32, device=device) / (h + eps) * self.scale
        x = torch.arange(1, w + 1, dtype=torch.float32, device=device) / (w + eps) * self.scale
        i = torch.arange(self.n_feats, dtype=torch.float32, device=device)
        dim_t = self.temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / self.n_feats)
        pos_y = y[:, None] / dim_t  # (h, n)
        pos_x = x[:, None] / dim_t  # (w, n)
        pos_y = torch.stack([pos_y[:, 0::2].sin(), pos_y[:, 1::2].cos()], dim=2).flatten(1)
        pos_x = torch.stack([pos_x[:, 0::2].sin(), pos_x[:, 1::2].cos()], dim=2).flatten(1)
        pos = torch.cat(
            [pos_y[:, None, :].expand(h, w, self.n_feats), pos_x[None, :, :].expand(h, w, self.n_feats)], dim=2
        )
        return pos.permute(2, 0, 1).unsqueeze(0)


class CrossAttentionLayer(nn.Module):
    """One DETR decoder layer, post-norm: BEV self-attention, cross-attention to SD tokens, FFN."""

    def __init__(self, d_model: int, heads: int, ffn: int, dropout: float, attn_dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, heads, dropout=attn_dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d_model, heads, dropout=attn_dropout, batch_first=True)
        self.linear1 = nn.Linear(d_model, ffn)
        self.linear2 = nn.Linear(ffn, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(
        self, q: Tensor, sd: Tensor, pos: Tensor, sd_pos: Tensor | None = None, sd_pad: Tensor | None = None
    ) -> Tensor:
        """``q`` (B, N, d) BEV queries, ``sd`` (B, M, d) SD keys/values, ``pos`` (1, N, d) the queries'
        position encoding; ``sd_pos`` (B or 1, M, d) the keys' (None: ``pos``, the raster's grid, N = M);
        ``sd_pad`` (B, M) bool, True at keys to ignore."""
        qp = q + pos
        keys = sd + (pos if sd_pos is None else sd_pos)
        q = self.norm1(q + self.dropout1(self.self_attn(qp, qp, q, need_weights=False)[0]))
        attended = self.cross_attn(q + pos, keys, sd, key_padding_mask=sd_pad, need_weights=False)[0]
        q = self.norm2(q + self.dropout2(attended))
        ff = self.linear2(self.dropout(torch.relu(self.linear1(q))))
        return self.norm3(q + self.dropout3(ff))


class SDCrossAttention(nn.Module):
    """``layers`` × :class:`CrossAttentionLayer` + final LayerNorm on (B, d, h, w) maps; PE added inside.

    ``dropout`` applies to the residual and FFN paths, ``attn_dropout`` (default: ``dropout``, as DETR /
    P-MapNet) to the attention probabilities. On the CPU a non-zero ``attn_dropout`` makes PyTorch fall
    back to its math attention kernel (it materialises the B × heads × N × N weights): at 1,250 tokens a
    training step's attention costs ~6× more.
    """

    def __init__(
        self, d_model: int, heads: int, ffn: int, layers: int, dropout: float, attn_dropout: float | None = None
    ) -> None:
        super().__init__()
        attn_dropout = dropout if attn_dropout is None else attn_dropout
        self.pos = SineEmbedding(d_model // 2)
        self.layers = nn.ModuleList(
            CrossAttentionLayer(d_model, heads, ffn, dropout, attn_dropout) for _ in range(layers)
        )
        self.norm = nn.LayerNorm(d_model)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(
        self,
        bev: Tensor,
        sd: Tensor | None,
        tokens: Tensor | None = None,
        token_pos: Tensor | None = None,
        token_pad: Tensor | None = None,
    ) -> Tensor:
        """``bev`` (B, d, h, w) queries; ``sd`` (B, d, h, w) SD raster tokens on the same grid (or None);
        ``tokens`` (B, P, d) SD polyline tokens with their key positions ``token_pos`` (B, P, d) and
        padding ``token_pad`` (B, P) bool (True: ignore). With both, the queries attend to the raster and
        the polyline keys together (one softmax)."""
        b, d, h, w = bev.shape
        pos = self.pos(h, w, bev.device).flatten(2).transpose(1, 2)  # (1, N, d)
        q = bev.flatten(2).transpose(1, 2)
        if tokens is None:
            if sd is None:
                raise ValueError("SDCrossAttention needs SD raster tokens, polyline tokens, or both")
            mem = sd.flatten(2).transpose(1, 2)
            for layer in self.layers:
                q = layer(q, mem, pos)
            return self.norm(q).transpose(1, 2).reshape(b, d, h, w)
        if token_pos is None or token_pad is None:
            raise ValueError("polyline tokens need their key positions and padding mask")
        mem, mem_pos, pad = tokens, token_pos, token_pad
        if sd is not None:
            raster = sd.flatten(2).transpose(1, 2)
            mem = torch.cat([raster, tokens], dim=1)
            mem_pos = torch.cat([pos.expand(b, -1, -1), token_pos], dim=1)
            pad = torch.cat([token_pad.new_zeros((b, raster.shape[1])), token_pad], dim=1)
        for layer in self.layers:
            q = layer(q, mem, pos, mem_pos, pad)
        return self.norm(q).transpose(1, 2).reshape(b, d, h, w)
