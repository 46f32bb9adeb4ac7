"""The SD-prior model (:class:`PMapNet`): a BEV source, an SD fusion with its decoder, three heads.

The parts are found by name in :mod:`pmapnet.registry`: ``model.bev_source`` (:mod:`.bev`) and
``model.fusion`` (:mod:`.fusion`; each mode documents its reference and fast variants). SD dropout
(``sd_dropout``, training only): the SD input of a seeded fraction of the samples is zeroed (their
polyline tokens all masked) in
:meth:`PMapNet.forward` (not in :meth:`PMapNet.forward_post_bev`, which is what ``bench`` times).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from ..config import ModelConfig
from ..errors import ConfigError, DataError
from .bev import BEVSource, batch_size, check_bev, make_bev_source, sample_index
from .fusion import Fusion, make_fusion
from .hashing import Stream, uniform
from .heads import HEAD_KEYS, to_memory_format
from .sd_tokens import TOKEN_KEYS


class PMapNet(nn.Module):
    """BEV source → SD fusion → decoder. ``forward(batch)`` → {"seg", "embedding", "direction", "bev", ...}.

    Batch keys (tensors on the model's device): ``sd`` (B, C_sd, H, W) float32 (unused with fusion
    ``none``), ``index`` (B,) int64 global sample indices (seed the simulation and SD dropout), and what
    the BEV source reads (``gt`` for ``observed``, ``bev`` for ``cached``, see :mod:`.bev`). Outputs:
    ``seg`` (B, 4, H, W) logits (bg, divider, ped_crossing, boundary), ``embedding`` (B, instance_dim,
    H, W), ``direction`` (B, n_direction, H, W) logits, ``bev`` the BEV map used, and the source's extras
    (``observation`` for ``observed``: the simulated class raster (B, 3|4, H, W)). Outputs are contiguous
    float32 (bfloat16 under autocast).

    ``bev_source``: a :class:`BEVSource` instance to use instead of building ``cfg.bev_source`` (its
    ``channels`` must be ``cfg.bev_channels``).
    """

    epoch: Tensor

    def __init__(self, cfg: ModelConfig, grid: EgoGrid, bev_source: BEVSource | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.bev_source: BEVSource = make_bev_source(cfg, grid) if bev_source is None else bev_source
        self.post_bev: Fusion = make_fusion(cfg)
        self.post_bev.range_m = (float(grid.range_x), float(grid.range_y))
        if cfg.sd_input != "raster" and not self.post_bev.reads_tokens:
            raise ConfigError(
                f"model.sd_input {cfg.sd_input!r}: fusion {cfg.fusion!r} reads no SD polyline tokens; use 'cross-attn'",
                key="model.sd_input",
            )
        if cfg.variant == "fast":
            to_memory_format(self.bev_source, torch.channels_last)
        self.register_buffer("epoch", torch.zeros((), dtype=torch.int64), persistent=False)

    @property
    def uses_sd(self) -> bool:
        """Whether the SD raster enters the model (the fusion's ``uses_sd``)."""
        return self.post_bev.uses_sd

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the coming batches: reseeds the simulation noise and the SD dropout draws."""
        self.epoch.fill_(int(epoch))
        self.bev_source.set_epoch(epoch)

    def sd_keep(self, batch: Mapping[str, Tensor]) -> Tensor:
        """(B, 1, 1, 1) float: 0 for the samples whose SD input SD dropout zeroes (seed, index, epoch)."""
        idx = sample_index(dict(batch))
        draw = uniform(self.cfg.seed, Stream.SD_DROPOUT, idx, self.epoch)
        return (draw >= self.cfg.sd_dropout).to(torch.float32).view(-1, 1, 1, 1)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        bev, extras = self.bev_source.forward_with_extras(batch)
        check_bev(self.bev_source, bev, batch_size(batch), self.cfg.bev_channels, self.grid.shape)
        sd: Tensor | None = None
        tokens: dict[str, Tensor] | None = None
        dropout = self.training and self.cfg.sd_dropout > 0
        keep = self.sd_keep(batch) if dropout and self.uses_sd else None
        if self.uses_sd and self.cfg.sd_input != "tokens":
            if "sd" not in batch:
                raise DataError(f"fusion {self.cfg.fusion!r} needs batch['sd'] (B, C_sd, H, W)")
            sd = batch["sd"].to(torch.float32)
            if keep is not None:
                sd = sd * keep
        if self.uses_sd and self.cfg.sd_input != "raster":
            missing = [k for k in TOKEN_KEYS if k not in batch]
            if missing:
                raise DataError(
                    f"model.sd_input {self.cfg.sd_input!r} needs the SD polyline tokens (batch {', '.join(missing)}); "
                    "build the cache with 'sdprior cache ... --sd-vectors'"
                )
            tokens = {k: batch[k] for k in TOKEN_KEYS}
            if keep is not None:  # SD dropout masks every token of a dropped sample
                tokens["sd_mask"] = tokens["sd_mask"].to(torch.bool) & keep.view(-1, 1).to(torch.bool)
        out = self.forward_post_bev(bev, sd, tokens)
        out["bev"] = bev
        out.update(extras)
        return out

    def forward_post_bev(
        self, bev: Tensor, sd: Tensor | None = None, tokens: dict[str, Tensor] | None = None
    ) -> dict[str, Tensor]:
        """The post-BEV model alone (what ``bench`` times): BEV map (B, C, H, W) + SD raster (+ the SD
        polyline tokens, ``sd_points``/``sd_attributes``/``sd_mask``, with ``model.sd_input`` tokens or
        both) → the heads."""
        outputs = self.post_bev(bev, sd, tokens=tokens) if self.cfg.sd_input != "raster" else self.post_bev(bev, sd)
        return {key: x.contiguous() for key, x in zip(HEAD_KEYS, outputs)}

    def post_bev_parameters(self) -> int:
        """Number of parameters after the BEV map (P-MapNet's count; excludes the BEV source)."""
        return sum(p.numel() for p in self.post_bev.parameters())


def build_model(cfg: ModelConfig, grid: EgoGrid, bev_source: BEVSource | None = None) -> PMapNet:
    """The model of ``cfg`` on ``grid`` (float32, on the CPU; move it with ``.to(device)``); ``bev_source``:
    an instance to use instead of building ``cfg.bev_source``."""
    if not isinstance(cfg, ModelConfig):
        raise TypeError(f"cfg must be a ModelConfig; got {type(cfg).__name__}")
    if not isinstance(grid, EgoGrid):
        raise TypeError(f"grid must be an sdprior EgoGrid; got {type(grid).__name__}")
    if bev_source is not None and getattr(bev_source, "channels", None) != cfg.bev_channels:
        raise DataError(
            f"the BEV source has {getattr(bev_source, 'channels', None)} channels; model.bev_channels is "
            f"{cfg.bev_channels}"
        )
    return PMapNet(cfg, grid, bev_source)
