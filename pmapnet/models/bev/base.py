"""The BEV-source contract: what produces the (B, C, H, W) BEV feature map the fusion consumes.

A BEV source is a :class:`BEVSource` (``pmapnet.BEVSource``): an ``nn.Module`` constructed with keyword
arguments ``channels`` (C) and ``grid`` (an :class:`sdprior.EgoGrid`), whose ``forward(batch)`` returns
(B, C, H, W) float with (H, W) = ``grid.shape`` (the sdprior raster layout: H lateral rows, W forward
columns). A user's own camera/LiDAR/radar encoder subclasses it in their own file and is named by
``module:Class`` (``pmapnet train --bev my_module:MyEncoder``); the built-ins are listed in
:data:`pmapnet.registry.BEV_SOURCES`. The model checks the shape of what a source returns
(:func:`check_bev`, a one-line :class:`~pmapnet.errors.PluginError` otherwise).

``batch`` holds tensors on the model's device: ``sd`` (B, C_sd, H, W), ``gt`` (B, 3, H, W) when the cache
has ground truth, ``instances`` / ``directions`` when cached, ``index`` (B,) int64 global sample indices
(seed per-sample randomness with them), plus the keys a source declares in :attr:`BEVSource.requires`
and the data loader provides (``"bev"``: cached BEV features, :mod:`pmapnet.data.dataset`).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from ...config import ModelConfig
from ...errors import PluginError


class BEVSource(nn.Module):
    """Base class of the BEV sources (see the module docstring).

    Subclasses call ``super().__init__(channels=channels, grid=grid)`` and implement ``forward``.
    Optional: :attr:`requires` (batch keys the data loader must provide), :meth:`set_epoch` (epoch of the
    coming batches, for epoch-dependent noise), :meth:`forward_with_extras` (outputs worth keeping, e.g.
    for pictures) and :meth:`from_config` (a built-in that needs more of the model configuration).
    """

    #: batch keys this source reads that the data loader provides on request (``"bev"``, ``"gt"``)
    requires: ClassVar[tuple[str, ...]] = ()

    def __init__(self, channels: int, grid: EgoGrid) -> None:
        super().__init__()
        self.channels = int(channels)
        self.grid = grid

    @classmethod
    def from_config(cls, cfg: ModelConfig, grid: EgoGrid) -> BEVSource:
        """The source of ``cfg`` on ``grid``: ``cls(channels=cfg.bev_channels, grid=grid)``."""
        return cls(channels=cfg.bev_channels, grid=grid)

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the coming batches (sources without epoch-dependent noise ignore it)."""

    def forward_with_extras(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """(the BEV map, extra outputs the model passes on, e.g. ``"observation"``); default: no extras."""
        return self(batch), {}


def batch_size(batch: dict[str, Tensor]) -> int:
    """Number of samples of a batch (from ``index``, ``sd``, ``gt`` or ``bev``)."""
    for key in ("index", "sd", "gt", "bev"):
        if key in batch:
            return int(batch[key].shape[0])
    raise KeyError("the batch has none of 'index', 'sd', 'gt', 'bev'")


def sample_index(batch: dict[str, Tensor]) -> Tensor:
    """(B,) int64 global sample indices (``batch["index"]``), which seed every per-sample random draw."""
    if "index" not in batch:
        raise KeyError("batch['index'] (B,) int64 global sample indices is needed to seed the random draws")
    return batch["index"].reshape(-1).to(torch.int64)


def check_bev(source: nn.Module, bev: object, batch: int, channels: int, shape: tuple[int, ...]) -> None:
    """A source's output must be a (batch, channels, H, W) floating tensor on the grid (one-line PluginError)."""
    name = f"{type(source).__module__}:{type(source).__qualname__}"
    if not isinstance(bev, Tensor):
        raise PluginError(f"BEV source {name} returned {type(bev).__name__}, not a tensor (B, C, H, W)")
    expected = (batch, channels, *shape)
    if tuple(bev.shape) != expected or not bev.is_floating_point():
        raise PluginError(
            f"BEV source {name} returned {tuple(bev.shape)} {bev.dtype}; the model expects a float tensor "
            f"{expected} (B, model.bev_channels, H, W on the grid)"
        )
