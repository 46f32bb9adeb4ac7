"""S+H: the SD-prior model followed by the HD prior's MAE (:class:`RefinedPMapNet`), and the MAE's
pre-training wrapper (:class:`MAEPretrainer`).

Refinement (P-MapNet's ``pmapnet_hd``): the SD model (S) predicts, its segmentation output (B, 4, H, W)
enters the pre-trained MAE, whose three heads are the refined prediction (S+H); the SD model's embedding
and direction outputs are kept (``sd_*``) but the loss applies to the refined ones. What the MAE reads
(``refine_input``, :data:`REFINE_INPUTS`):

- ``logits``: the SD model's raw segmentation logits (P-MapNet's code), although pre-training showed the
  MAE binary 0/1 maps;
- ``probabilities``: ``softmax`` over the 4 channels [bg, divider, ped_crossing, boundary] (the paper's
  text: the initial prediction's probabilities), in [0, 1] like the pre-training input.

``freeze_sd``: the SD model's parameters get ``requires_grad = False``, it runs under ``no_grad`` and stays
in eval mode (BatchNorm statistics, dropout, SD dropout) even when ``.train()`` is called: only the MAE is
fine-tuned (P-MapNet's optional ``freeze_backbone``). Otherwise gradients reach both parts (end to end, as
P-MapNet's shipped configs).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from ...config import REFINE_INPUTS, MAEConfig, MaskConfig
from ..bev import sample_index
from ..heads import HEAD_KEYS
from ..sd_prior import PMapNet
from .mae import MapMAE
from .masking import mask_map, to_map_channels


class MAEPretrainer(nn.Module):
    """MAE pre-training on GT: ``forward(batch)`` masks ``batch["gt"]`` and reconstructs it.

    ``batch``: ``gt`` (B, 3, H, W) 0/1 and ``index`` (B,) int64 (seeds the masks with the epoch). Returns the
    MAE's ``seg`` / ``embedding`` / ``direction``, ``masked`` (B, 4, H, W) bool and ``input`` (the masked map
    raster the MAE read); see :func:`~.masking.mask_map`. The masks are drawn at the epoch of
    :meth:`set_epoch`, in training and in eval mode alike (validation, ``pmapnet eval`` and ``predict`` set
    :data:`pmapnet.engine.validate.EVAL_EPOCH`, an epoch no training uses). ``cfg`` is the MAE's config with ``mask`` = the
    masking used (``mask`` argument, default ``mae.cfg.mask``); ``grid`` is the MAE's grid.
    """

    epoch: Tensor

    def __init__(self, mae: MapMAE, cfg: MaskConfig | None = None) -> None:
        super().__init__()
        if not isinstance(mae, MapMAE):
            raise TypeError(f"mae must be a MapMAE; got {type(mae).__name__}")
        mask = mae.cfg.mask if cfg is None else cfg
        if not isinstance(mask, MaskConfig):
            raise TypeError(f"cfg must be a MaskConfig; got {type(mask).__name__}")
        self.mae = mae
        self.cfg: MAEConfig = mae.cfg.replace(mask=mask)
        self.grid = mae.grid
        self.register_buffer("epoch", torch.zeros((), dtype=torch.int64), persistent=False)

    @property
    def mask_cfg(self) -> MaskConfig:
        return self.cfg.mask

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the coming batches: reseeds the masks."""
        self.epoch.fill_(int(epoch))

    def forward(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        x = to_map_channels(batch["gt"])
        masked_input, masked = mask_map(x, self.cfg.mask, sample_index(dict(batch)), self.epoch)
        out = self.mae(masked_input)
        out["masked"] = masked
        out["input"] = masked_input
        return out


class RefinedPMapNet(nn.Module):
    """S+H (module docstring): ``forward(batch)`` → the SD model's outputs as ``sd_seg``, ``sd_embedding``,
    ``sd_direction``, the refined ``seg``, ``embedding``, ``direction``, and ``bev`` (and ``observation``
    for the ``observed`` source) passed through. ``cfg`` / ``grid`` are the SD model's; ``mae_cfg`` the MAE's.
    """

    def __init__(self, sd_model: PMapNet, mae: MapMAE, refine_input: str = "logits", freeze_sd: bool = False) -> None:
        super().__init__()
        if not isinstance(sd_model, PMapNet):
            raise TypeError(f"sd_model must be a PMapNet; got {type(sd_model).__name__}")
        if not isinstance(mae, MapMAE):
            raise TypeError(f"mae must be a MapMAE; got {type(mae).__name__}")
        if refine_input not in REFINE_INPUTS:
            raise ValueError(f"refine_input: unknown value {refine_input!r}; use one of: {', '.join(REFINE_INPUTS)}")
        if tuple(sd_model.grid.shape) != tuple(mae.grid.shape):
            raise ValueError(f"the MAE's grid {mae.grid.shape} differs from the SD model's {sd_model.grid.shape}")
        if mae.cfg.seg_channels != sd_model.cfg.seg_channels:
            raise ValueError(
                f"the MAE reads {mae.cfg.seg_channels} channels; the SD model outputs {sd_model.cfg.seg_channels}"
            )
        self.sd_model = sd_model
        self.mae = mae
        self.refine_input = refine_input
        self.freeze_sd = bool(freeze_sd)
        self.cfg = sd_model.cfg
        self.mae_cfg = mae.cfg
        self.grid = sd_model.grid
        if self.freeze_sd:
            self.sd_model.requires_grad_(False)
            self.sd_model.eval()

    def train(self, mode: bool = True) -> RefinedPMapNet:
        super().train(mode)
        if self.freeze_sd:
            self.sd_model.eval()
        return self

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the coming batches (the SD model's simulation noise and SD dropout)."""
        self.sd_model.set_epoch(epoch)

    def forward_sd(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The SD model's outputs alone (S)."""
        if self.freeze_sd:
            with torch.no_grad():
                return self.sd_model(batch)
        return self.sd_model(batch)

    def mae_input(self, seg: Tensor) -> Tensor:
        """What the MAE reads from the SD model's segmentation logits (B, 4, H, W): see the module docstring."""
        return seg if self.refine_input == "logits" else torch.softmax(seg.to(torch.float32), dim=1)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        sd = self.forward_sd(batch)
        refined = self.mae(self.mae_input(sd["seg"]))
        out = {f"sd_{key}": sd[key] for key in HEAD_KEYS}
        out.update(refined)
        for key in ("bev", "observation"):
            if key in sd:
                out[key] = sd[key]
        return out
