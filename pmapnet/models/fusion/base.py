"""The fusion contract: everything after the BEV map — SD fusion and the three-head decoder.

A fusion mode is a :class:`Fusion` subclass, built by ``from_config(cfg)`` from the
:class:`~pmapnet.config.ModelConfig`; ``forward(bev (B, C, H, W), sd (B, C_sd, H, W) | None)`` returns the
three head outputs in :data:`~pmapnet.models.heads.HEAD_KEYS` order. The built-ins are listed in
:data:`pmapnet.registry.FUSIONS` (one module each in this package); a plug-in is named ``module:Class``.
Each mode builds both variants: ``reference`` (P-MapNet's structure) and ``fast`` (the same inputs,
outputs and fusion semantics, cheaper: :class:`~pmapnet.models.decoder.FastDecoder`, channels-last).

Submodules are created in a fixed order and under fixed names in every mode: the order sets the seeded
initialisation, the names the checkpoint keys (``post_bev.<name>...``).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from ...config import ModelConfig
from ...errors import DataError
from ..decoder import FastDecoder, ReferenceDecoder
from ..heads import to_memory_format


class Fusion(nn.Module):
    """Base of the fusion modes (see the module docstring). ``uses_sd``: whether ``forward`` reads the SD raster."""

    uses_sd: ClassVar[bool] = True
    #: whether ``forward`` takes ``tokens=`` (the SD polyline tokens, ``model.sd_input`` tokens / both)
    reads_tokens: ClassVar[bool] = False

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.fast = cfg.variant == "fast"
        #: the patch (X forward, Y lateral) metres; set by PMapNet (polyline tokens are normalised by it)
        self.range_m: tuple[float, float] | None = None

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> Fusion:
        """The fusion of ``cfg`` (float32, CPU)."""
        return cls(cfg)

    # -- helpers of the built-in modes --------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Stride-2 steps from the BEV map to the token grid: log2(``downsample``)."""
        return self.cfg.downsample.bit_length() - 1

    def make_decoder(self, c_in: int) -> FastDecoder | ReferenceDecoder:
        """The variant's decoder on ``c_in`` channels with the three heads (seg, instance embedding, direction).

        Every fusion builds it before its own SD modules, so that with the same seed the decoder of each
        fusion (of the same input width) starts from the same weights as ``none``'s: a comparison of fusions
        trained with one seed then differs by the SD path, not by where the random stream put the decoder."""
        cfg = self.cfg
        heads = (cfg.seg_channels, cfg.instance_dim, cfg.n_direction)
        decoder = FastDecoder if self.fast else ReferenceDecoder
        return decoder(c_in, cfg.decoder_width, cfg.decoder_blocks, heads)

    def finish_layout(self) -> None:
        """The fast variant runs channels-last; its decoder's 1×1 heads on NCHW features (NCHW outputs)."""
        if self.fast:
            to_memory_format(self, torch.channels_last)
            decoder = getattr(self, "decoder", None)
            if isinstance(decoder, FastDecoder):
                to_memory_format(decoder.heads, torch.contiguous_format)

    def inputs(self, bev: Tensor, sd: Tensor | None) -> tuple[Tensor, Tensor]:
        """``bev`` and ``sd`` in the variant's layout, ``sd`` in ``bev``'s dtype (a fusion without SD input
        gets an empty placeholder); refuses a missing SD raster."""
        if sd is None:
            if self.uses_sd:
                raise DataError(f"fusion {type(self).__name__} needs the SD raster (sd)")
            sd = bev.new_empty((0,))
        elif self.fast:
            sd = sd.contiguous(memory_format=torch.channels_last)
        if self.fast:
            bev = bev.contiguous(memory_format=torch.channels_last)
        return bev, sd.to(bev.dtype)

    def forward(self, bev: Tensor, sd: Tensor | None = None) -> list[Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError
