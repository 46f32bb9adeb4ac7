"""``cached``: precomputed BEV features, for users who run their own encoder offline."""

from __future__ import annotations

from typing import ClassVar

from torch import Tensor

from sdprior.grid import EgoGrid

from ...errors import DataError
from .base import BEVSource


class CachedBEV(BEVSource):
    """Returns ``batch["bev"]`` (B, C, H, W) as float32: features the data loader reads by sample id
    (file layout: :mod:`pmapnet.data.dataset`)."""

    requires: ClassVar[tuple[str, ...]] = ("bev",)

    def __init__(self, channels: int, grid: EgoGrid | None = None) -> None:
        super().__init__(channels=channels, grid=grid)  # type: ignore[arg-type]

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        if "bev" not in batch:
            raise DataError("bev_source 'cached' needs batch['bev'] (B, C, H, W) precomputed BEV features")
        bev = batch["bev"]
        if bev.dim() != 4 or bev.shape[1] != self.channels:
            raise DataError(f"batch['bev'] must be (B, {self.channels}, H, W); got {tuple(bev.shape)}")
        return bev.float()
