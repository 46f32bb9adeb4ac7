"""The HD-map prior: the masked autoencoder (:mod:`.mae`), its pre-training masking (:mod:`.masking`),
the pre-training wrapper and the S+H refinement (:mod:`.refine`)."""

from __future__ import annotations

from .mae import MapMAE, build_mae
from .masking import mask_map, to_map_channels
from .refine import MAEPretrainer, RefinedPMapNet

__all__ = ["MAEPretrainer", "MapMAE", "RefinedPMapNet", "build_mae", "mask_map", "to_map_channels"]
