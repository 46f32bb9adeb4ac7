"""The model: a BEV source, SD fusion and a three-head BEV decoder (:class:`PMapNet`).

``variant = "reference"`` is P-MapNet's ``PMapNet_SD`` structure (MODEL_REFERENCE.md), fusion by fusion:

- ``cross-attn``: ``conv_bev`` (log2(downsample) k4 s2 convs C → C) → 1×1 ``input_proj`` C → d_model;
  ``conv_osm`` on the SD raster to the same token grid; :class:`~.fusion.SDCrossAttention`; ``conv_up``
  (transposed convs d_model → C → C → C) back to H × W; :class:`~.decoder.ReferenceDecoder` (BevEncode).
  Like P-MapNet, no skip from the full-resolution BEV: everything passes the token bottleneck.
  C = 192, C_sd = 1: 11,628,505 parameters, P-MapNet's count.
- ``none``: the decoder on the BEV map alone (HDMapNet, which is the paper's "no SD" row).
- ``concat``: the decoder on [BEV, SD raster] (C + C_sd channels; the paper's "simple concat").
- ``cnn-concat``: ``conv_osm`` features (d_model at /downsample) upsampled bilinearly to H × W and
  concatenated to the BEV map (C + d_model channels; the paper's "CNN concat", whose exact layers it
  does not give: this is our choice).

``variant = "fast"``: same inputs, outputs and fusion semantics, built from the profile of the reference
(C = 192, 120 × 60 m @0.3 m, 2 CPU threads: the three full-resolution head decoders are ~70 % of the
time, the 7×7 stem and the full-resolution ``conv_up``/``conv_bev`` layers most of the rest):
:class:`~.decoder.FastDecoder` (3×3 stride-2 stem, one shared head decoder), channels-last tensors, and
for ``cross-attn`` the BEV tokens are taken from the decoder's stem output at H/2 (so the first
full-resolution C → C conv of ``conv_bev`` disappears), ``conv_up`` returns to H/2 only (w channels)
and is ADDED to the stem features (a skip that the reference lacks: the decoder also sees the BEV at
H/2, not only through the token bottleneck), then the decoder's trunk and heads run as usual. For
``concat`` the SD raster gets its own 3×3 stride-2 conv whose output is added to the stem conv's before
its BN (the same function as a stem conv over [BEV, SD], without the concatenated full-resolution
tensor: the concatenation alone cost ~20 % of the forward); for ``cnn-concat`` the SD features,
upsampled to H/2 only, enter the same way through a 1×1 conv. The fast
variant also drops the dropout on the attention probabilities (``attn_dropout`` None → 0; residual and
FFN dropout stay): on the CPU it forces PyTorch's math attention kernel, which materialises the
B × 8 × 1250 × 1250 weights and makes a training step several times slower.

SD dropout (``sd_dropout``, training only): the SD input of a seeded fraction of the samples is zeroed
in :meth:`PMapNet.forward` (not in :meth:`PMapNet.forward_post_bev`, which is what ``bench`` times).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from .bev import STREAM_SD_DROPOUT, BEVSource, SimulatedObservation, make_bev_source, sample_index
from .config import ModelConfig
from .decoder import FastDecoder, ReferenceDecoder, conv_bn_relu, resize_to
from .fusion import SDCrossAttention, down_stack, sd_encoder, up_stack
from .hashing import uniform

#: output keys of the three heads, in head order
HEAD_KEYS: tuple[str, ...] = ("seg", "embedding", "direction")


def to_memory_format(module: nn.Module, memory_format: torch.memory_format) -> nn.Module:
    """``module.to(memory_format=...)`` (in place; the 4-d parameters and buffers change layout)."""
    return module.to(memory_format=memory_format)  # type: ignore[call-overload]


class PostBEV(nn.Module):
    """Everything after the BEV map: ``forward(bev (B, C, H, W), sd (B, C_sd, H, W) | None)`` → [seg, emb, dir]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.fusion = cfg.fusion
        self.fast = cfg.variant == "fast"
        c, w, d = cfg.bev_channels, cfg.decoder_width, cfg.d_model
        steps = cfg.downsample.bit_length() - 1
        heads = (cfg.seg_channels, cfg.embed_dim, cfg.n_direction)
        decoder = FastDecoder if self.fast else ReferenceDecoder
        if cfg.fusion in ("cross-attn", "cnn-concat"):
            self.sd_encoder = sd_encoder(cfg.sd_channels, cfg.sd_hidden, d, steps)
        c_in = {"none": c, "concat": c + cfg.sd_channels, "cnn-concat": c + d, "cross-attn": c}[cfg.fusion]
        if self.fast and cfg.fusion in ("concat", "cnn-concat"):
            # fast: the SD part of the decoder's stem convolution is its own conv, added before the stem's
            # BN (= a conv over the concatenation, without the concatenated full-resolution tensor)
            c_in = c
            self.sd_stem = (
                nn.Conv2d(cfg.sd_channels, w, 3, 2, 1, bias=False)
                if cfg.fusion == "concat"
                else nn.Conv2d(d, w, 1, bias=False)  # on the SD features upsampled to H/2
            )
        self.decoder = decoder(c_in, w, cfg.decoder_blocks, heads)
        if cfg.fusion == "cross-attn":
            # fast: no dropout on the attention probabilities by default (see SDCrossAttention)
            attn_dropout = cfg.attn_dropout if cfg.attn_dropout is not None else (0.0 if self.fast else cfg.dropout)
            self.attention = SDCrossAttention(d, cfg.heads, cfg.ffn, cfg.layers, cfg.dropout, attn_dropout)
            if not self.fast:
                self.bev_encoder = down_stack(c, [c] * steps)  # conv_bev
                self.input_proj = nn.Conv2d(c, d, 1)
                self.up: nn.Module = up_stack(d, [c] * steps)  # conv_up
            else:
                tokens = 2 * w if steps > 1 else w
                self.bev_encoder = down_stack(w, [tokens] * (steps - 1))  # after the shared stride-2 stem
                self.input_proj = nn.Conv2d(tokens, d, 1)
                self.up = up_stack(d, [tokens] * (steps - 2) + [w]) if steps > 1 else conv_bn_relu(d, w, 1)
        if self.fast:
            to_memory_format(self, torch.channels_last)
            if isinstance(self.decoder, FastDecoder):  # the 1×1 heads run on NCHW features: NCHW outputs
                to_memory_format(self.decoder.heads, torch.contiguous_format)

    def forward(self, bev: Tensor, sd: Tensor | None = None) -> list[Tensor]:
        size = bev.shape[-2:]
        if self.fusion != "none" and sd is None:
            raise ValueError(f"fusion {self.fusion!r} needs the SD raster (sd)")
        if self.fast:
            bev = bev.contiguous(memory_format=torch.channels_last)
            if sd is not None:
                sd = sd.contiguous(memory_format=torch.channels_last)
        if self.fusion == "none":
            return self.decoder(bev)
        assert sd is not None
        sd = sd.to(bev.dtype)
        if self.fusion == "concat":
            if self.fast:
                assert isinstance(self.decoder, FastDecoder)
                return self.decoder(bev, extra=self.sd_stem(sd))
            return self.decoder(torch.cat([bev, sd], dim=1))
        if self.fusion == "cnn-concat":
            if self.fast:
                assert isinstance(self.decoder, FastDecoder)
                half = ((size[0] + 1) // 2, (size[1] + 1) // 2)  # the stride-2 stem's output size
                return self.decoder(bev, extra=self.sd_stem(resize_to(self.sd_encoder(sd), half)))
            return self.decoder(torch.cat([bev, resize_to(self.sd_encoder(sd), size)], dim=1))
        sd_tokens = self.sd_encoder(sd)
        if not self.fast:
            q = self.input_proj(self.bev_encoder(bev))
            fused = self.attention(q, resize_to(sd_tokens, q.shape[-2:]))
            assert isinstance(self.decoder, ReferenceDecoder)
            return self.decoder(resize_to(self.up(fused), size))
        assert isinstance(self.decoder, FastDecoder)
        stem = self.decoder.stem(bev)
        q = self.input_proj(self.bev_encoder(stem))
        fused = self.attention(q, resize_to(sd_tokens, q.shape[-2:]))
        return self.decoder.from_stem(stem + resize_to(self.up(fused), stem.shape[-2:]), size)


class PMapNet(nn.Module):
    """BEV source → SD fusion → decoder. ``forward(batch)`` → {"seg", "embedding", "direction", "bev"[, "observation"]}.

    Batch keys (tensors on the model's device): ``sd`` (B, C_sd, H, W) float32 (unused with fusion
    ``none``), ``gt`` (B, 3, H, W) 0/1 (read by the ``observed`` source only), optional ``instances``
    (B, 3, H, W) int, ``index`` (B,) int64 global sample indices (seed the simulation and SD dropout),
    ``bev`` (B, C, H, W) for the ``cached`` source. Outputs: ``seg`` (B, 4, H, W) logits (bg, divider,
    ped_crossing, boundary), ``embedding`` (B, embed_dim, H, W), ``direction`` (B, n_direction, H, W)
    logits, ``bev`` the BEV map used, and for the ``observed`` source ``observation``, the simulated
    class raster (B, 3|4, H, W). Outputs are contiguous float32 (bfloat16 under autocast).
    """

    epoch: Tensor

    def __init__(self, cfg: ModelConfig, grid: EgoGrid) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.bev_source: BEVSource = make_bev_source(cfg, grid)
        self.post_bev = PostBEV(cfg)
        if cfg.variant == "fast":
            to_memory_format(self.bev_source, torch.channels_last)
        self.register_buffer("epoch", torch.zeros((), dtype=torch.int64), persistent=False)

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the coming batches: reseeds the simulation noise and the SD dropout draws."""
        self.epoch.fill_(int(epoch))
        self.bev_source.set_epoch(epoch)

    def sd_keep(self, batch: Mapping[str, Tensor]) -> Tensor:
        """(B, 1, 1, 1) float: 0 for the samples whose SD input SD dropout zeroes (seed, index, epoch)."""
        idx = sample_index(dict(batch))
        draw = uniform(self.cfg.seed, STREAM_SD_DROPOUT, idx, self.epoch)
        return (draw >= self.cfg.sd_dropout).to(torch.float32).view(-1, 1, 1, 1)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        observation: Tensor | None = None
        if isinstance(self.bev_source, SimulatedObservation):
            observation = self.bev_source.simulate(batch)
            bev = self.bev_source.lift(observation)
        else:
            bev = self.bev_source(batch)
        sd: Tensor | None = None
        if self.cfg.uses_sd:
            if "sd" not in batch:
                raise KeyError(f"fusion {self.cfg.fusion!r} needs batch['sd'] (B, C_sd, H, W)")
            sd = batch["sd"].to(torch.float32)
            if self.training and self.cfg.sd_dropout > 0:
                sd = sd * self.sd_keep(batch)
        out = self.forward_post_bev(bev, sd)
        out["bev"] = bev
        if observation is not None:
            out["observation"] = observation
        return out

    def forward_post_bev(self, bev: Tensor, sd: Tensor | None = None) -> dict[str, Tensor]:
        """The post-BEV model alone (what ``bench`` times): BEV map (B, C, H, W) + SD raster → the heads."""
        outputs = self.post_bev(bev, sd)
        return {key: x.contiguous() for key, x in zip(HEAD_KEYS, outputs)}

    def post_bev_parameters(self) -> int:
        """Number of parameters after the BEV map (P-MapNet's count; excludes the BEV source)."""
        return sum(p.numel() for p in self.post_bev.parameters())


def build_model(cfg: ModelConfig, grid: EgoGrid) -> PMapNet:
    """The model of ``cfg`` on ``grid`` (float32, on the CPU; move it with ``.to(device)``)."""
    if not isinstance(cfg, ModelConfig):
        raise TypeError(f"cfg must be a ModelConfig; got {type(cfg).__name__}")
    if not isinstance(grid, EgoGrid):
        raise TypeError(f"grid must be an sdprior EgoGrid; got {type(grid).__name__}")
    return PMapNet(cfg, grid)
