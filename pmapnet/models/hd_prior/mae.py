"""The HD-map prior: a ViT masked autoencoder over the 4-channel map raster (:class:`MapMAE`).

``variant = "reference"`` is P-MapNet's ``vit_base_patch8`` MAE head (MODEL_REFERENCE.md, "HD prior"):

- patch embedding: Conv 4 → D, kernel = stride = ``patch`` (1,250 tokens at 200 × 400, patch 8); a learned
  position embedding (1, N, D); ``depth`` pre-norm transformer blocks (LayerNorm, multi-head self-attention
  with ``qkv_bias``, LayerNorm, MLP D → ``mlp_ratio``·D → D with GELU; residuals); a final LayerNorm.
  No class token, no mask token, no token dropping: masked areas are zeroed in the input (see
  :mod:`.masking`) and every token is encoded.
- tokens (B, D, H/p, W/p) → two ConvTranspose k4 s2 p1 D → D (no activation between) → bilinear to the
  canvas → 1×1 conv D → D + BN (no ReLU) → the SD model's BEV decoder
  (:class:`~.decoder.ReferenceDecoder`, C_in = D) with its three heads: seg (4), embedding (16), direction
  (37). D = 768: **115,739,705 parameters**, P-MapNet's 116,707,617 less its 967,912 unused ones (timm's
  own patch embedding 197,376 and classifier 769,000, the class token and one position row 768 each).

Where we differ from the reference: our own blocks, not timm's (the same layer structure and
initialisation: truncated normal 0.02 for the linear layers and the position embedding, LayerNorm
eps 1e-6), attention through ``F.scaled_dot_product_attention`` without dropout on the attention
probabilities (timm's ``attn_drop`` is 0 in the reference too); no ImageNet / MAE checkpoint (P-MapNet
only loads one for its 60 m config); the 1×1 conv runs BEFORE the bilinear upsampling and the BN after
it: the 1×1 conv and a bilinear resize commute exactly (one mixes channels, the other pixels with
weights summing to 1), so this is the reference's function at a quarter of that conv's cost; H or W not
divisible by ``patch`` (the reference asserts): the input is zero-padded at the bottom / right to a
multiple of ``patch``, upsampled to the padded size and cropped back, so each output pixel stays aligned
with its input pixel.

``variant = "fast"``: the same ViT; the full-resolution part goes: the two transposed convs narrow the
channels (D → max(D/2, w) → max(D/4, w), w = ``decoder_width``), a 1×1 conv + BN + ReLU to w at H/2
(for patch 8 the transposed convs already end there; other patches: bilinear to H/2), and that map is
the stem output of a :class:`~.decoder.FastDecoder` (``from_stem``): no D-channel full-resolution map, no
7×7 stem conv over it, and one shared head decoder instead of three. D = 768: 95,266,873 parameters.
Both variants run their convolutional part channels-last (the ViT's tokens already come out in that
layout; the same function).

Measured (this machine's 2 CPU threads, torch 2.13, batch 1, input (1, 4, 200, 400), eval, no_grad,
median of 5 after warm-up, other jobs idle): reference variant ~4.0 s a forward (3.96 / 4.08 s in two
runs; P-MapNet's own head ~4.3 s): the ViT ~1.2 s, the three full-resolution head decoders ~1.2 s, the
transposed convs ~0.55 s, the 7×7 stem over 768 channels ~0.4 s. Fast variant ~1.6 s (1.56 s), of which
the ViT (the same in both) is ~1.2 s.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from ...config import MAEConfig
from ..decoder import FastDecoder, ReferenceDecoder, conv_bn_relu
from ..heads import HEAD_KEYS, to_memory_format


class Attention(nn.Module):
    """Multi-head self-attention on (B, N, D) tokens: fused qkv projection, SDPA, output projection."""

    def __init__(self, dim: int, heads: int, qkv_bias: bool, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4).unbind(0)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, heads, N, d / heads)
        return self.proj_drop(self.proj(y.transpose(1, 2).reshape(b, n, d)))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(LN(x)), then x + MLP(LN(x)) (GELU), timm's ViT block."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, qkv_bias: bool, dropout: float) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, qkv_bias, dropout)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim), nn.Dropout(dropout)
        )

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def _init_vit(module: nn.Module) -> None:
    """timm's ViT initialisation: truncated normal (std 0.02) linear weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


class MapMAE(nn.Module):
    """The MAE (module docstring): ``forward(x (B, 4, H, W))`` → {"seg", "embedding", "direction"}.

    ``x`` is a map raster [bg, divider, ped_crossing, boundary] on ``grid`` (H, W = ``grid.shape``): masked
    GT in pre-training, the SD model's segmentation output in refinement. Outputs: ``seg`` (B, 4, H, W)
    logits, ``embedding`` (B, instance_dim, H, W), ``direction`` (B, n_direction, H, W) logits, contiguous.
    """

    def __init__(self, cfg: MAEConfig, grid: EgoGrid) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.fast = cfg.variant == "fast"
        h, w = grid.shape
        p, d, width = cfg.patch, cfg.vit_dim, cfg.decoder_width
        self.padded = (math.ceil(h / p) * p, math.ceil(w / p) * p)
        self.tokens_shape = (self.padded[0] // p, self.padded[1] // p)
        n_tokens = self.tokens_shape[0] * self.tokens_shape[1]
        self.patch_embed = nn.Conv2d(cfg.seg_channels, d, p, p)
        self.pos_embed = nn.Parameter(torch.zeros(1, n_tokens, d))
        self.pos_drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(
            Block(d, cfg.heads, cfg.mlp_ratio, cfg.qkv_bias, cfg.dropout) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(d, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.apply(_init_vit)
        heads = (cfg.seg_channels, cfg.instance_dim, cfg.n_direction)
        self.decoder: ReferenceDecoder | FastDecoder
        self.proj: nn.Module
        if not self.fast:
            self.up = nn.Sequential(nn.ConvTranspose2d(d, d, 4, 2, 1), nn.ConvTranspose2d(d, d, 4, 2, 1))
            self.proj = nn.Conv2d(d, d, 1, bias=False)  # runs before the bilinear resize (commutes)
            self.proj_bn = nn.BatchNorm2d(d)
            self.decoder = ReferenceDecoder(d, width, cfg.decoder_blocks, heads)
        else:
            c1, c2 = max(d // 2, width), max(d // 4, width)
            self.up = nn.Sequential(nn.ConvTranspose2d(d, c1, 4, 2, 1), nn.ConvTranspose2d(c1, c2, 4, 2, 1))
            self.proj = conv_bn_relu(c2, width, 1)
            self.decoder = FastDecoder(width, width, cfg.decoder_blocks, heads)
            del self.decoder.stem  # the stem's job (features at H/2, w channels) is done by up + proj
        # the convolutional part runs channels-last (the ViT's tokens already come out in that layout);
        # the fast decoder's 1x1 heads on NCHW features, so that its outputs come out contiguous
        for part in (self.up, self.proj, getattr(self, "proj_bn", None), self.decoder):
            if part is not None:
                to_memory_format(part, torch.channels_last)
        if self.fast:
            to_memory_format(self.decoder.heads, torch.contiguous_format)

    def parameters_count(self) -> int:
        """Number of parameters (all of them are used)."""
        return sum(p.numel() for p in self.parameters())

    def encode(self, x: Tensor) -> Tensor:
        """ViT features (B, D, ⌈H/p⌉, ⌈W/p⌉) of the map raster (B, 4, H, W)."""
        b, c, h, w = x.shape
        if c != self.cfg.seg_channels or (h, w) != tuple(self.grid.shape):
            raise ValueError(
                f"MapMAE input must be (B, {self.cfg.seg_channels}, {self.grid.shape[0]}, {self.grid.shape[1]}); "
                f"got {tuple(x.shape)}"
            )
        ph, pw = self.padded
        if (ph, pw) != (h, w):
            x = F.pad(x, (0, pw - w, 0, ph - h))
        t = self.patch_embed(x)
        hp, wp = t.shape[-2:]
        t = self.pos_drop(t.flatten(2).transpose(1, 2) + self.pos_embed)
        for block in self.blocks:
            t = block(t)
        return self.norm(t).transpose(1, 2).reshape(b, -1, hp, wp)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        h, w = x.shape[-2:]
        y = self.up(self.encode(x).contiguous(memory_format=torch.channels_last))
        if isinstance(self.decoder, FastDecoder):
            half = (math.ceil(self.padded[0] / 2), math.ceil(self.padded[1] / 2))
            y = _resize(self.proj(y), half)[..., : math.ceil(h / 2), : math.ceil(w / 2)]
            outputs = self.decoder.from_stem(y, (h, w))
        else:
            y = _resize(self.proj(y), self.padded)[..., :h, :w]
            outputs = self.decoder(self.proj_bn(y))
        return {key: out.contiguous() for key, out in zip(HEAD_KEYS, outputs)}


def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize with ``align_corners=False`` (P-MapNet's ``nn.Upsample``); identity when equal."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def build_mae(cfg: MAEConfig, grid: EgoGrid) -> MapMAE:
    """The MAE of ``cfg`` on ``grid`` (float32, on the CPU; move it with ``.to(device)``)."""
    if not isinstance(cfg, MAEConfig):
        raise TypeError(f"cfg must be an MAEConfig; got {type(cfg).__name__}")
    if not isinstance(grid, EgoGrid):
        raise TypeError(f"grid must be an sdprior EgoGrid; got {type(grid).__name__}")
    return MapMAE(cfg, grid)
