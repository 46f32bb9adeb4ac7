"""pmapnet models: :func:`build_model` (a :class:`PMapNet` from a :class:`ModelConfig` on an
:class:`sdprior.EgoGrid`), the BEV sources and the building blocks; the HD prior: :func:`build_mae` (a
:class:`MapMAE` from an :class:`MAEConfig`), its masking, :class:`MAEPretrainer` and :class:`RefinedPMapNet`."""

from __future__ import annotations

from .bev import BEVSource, CachedBEV, SDOnlyBEV, SimulatedObservation, make_bev_source
from .config import (
    BEV_SOURCES,
    CPU_SMALL,
    FUSION_MODES,
    MAE_CPU_SMALL,
    MAE_TINY,
    MASK_MODES,
    TINY,
    VARIANTS,
    MAEConfig,
    MaskConfig,
    ModelConfig,
    ObservedConfig,
)
from .mae import MapMAE, build_mae
from .masking import mask_map, to_map_channels
from .pmapnet import HEAD_KEYS, PMapNet, PostBEV, build_model
from .refine import REFINE_INPUTS, MAEPretrainer, RefinedPMapNet

__all__ = [
    "BEV_SOURCES",
    "CPU_SMALL",
    "FUSION_MODES",
    "HEAD_KEYS",
    "MAE_CPU_SMALL",
    "MAE_TINY",
    "MASK_MODES",
    "REFINE_INPUTS",
    "TINY",
    "VARIANTS",
    "BEVSource",
    "CachedBEV",
    "MAEConfig",
    "MAEPretrainer",
    "MapMAE",
    "MaskConfig",
    "ModelConfig",
    "ObservedConfig",
    "PMapNet",
    "PostBEV",
    "RefinedPMapNet",
    "SDOnlyBEV",
    "SimulatedObservation",
    "build_mae",
    "build_model",
    "make_bev_source",
    "mask_map",
    "to_map_channels",
]
