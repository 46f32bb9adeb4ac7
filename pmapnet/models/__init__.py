"""pmapnet models: :func:`build_model` (a :class:`PMapNet` from a :class:`ModelConfig` on an
:class:`sdprior.EgoGrid`), the BEV sources and the building blocks."""

from __future__ import annotations

from .bev import BEVSource, CachedBEV, SDOnlyBEV, SimulatedObservation, make_bev_source
from .config import BEV_SOURCES, CPU_SMALL, FUSION_MODES, TINY, VARIANTS, ModelConfig, ObservedConfig
from .pmapnet import HEAD_KEYS, PMapNet, PostBEV, build_model

__all__ = [
    "BEV_SOURCES",
    "CPU_SMALL",
    "FUSION_MODES",
    "HEAD_KEYS",
    "TINY",
    "VARIANTS",
    "BEVSource",
    "CachedBEV",
    "ModelConfig",
    "ObservedConfig",
    "PMapNet",
    "PostBEV",
    "SDOnlyBEV",
    "SimulatedObservation",
    "build_model",
    "make_bev_source",
]
