"""pmapnet's configuration, torch-free: ``import pmapnet.config`` loads no torch, so a data-loading or
sweep script can read and validate a run's ``config.toml`` cheaply.

- :class:`RunConfig` (:mod:`.run`): the seven tables of a run, TOML I/O (:func:`load_config`,
  :func:`to_toml`, :func:`read_toml`), dotted overrides;
- the tables: :class:`ModelConfig`, :class:`ObservedConfig`, :class:`LidarConfig`, :class:`CameraConfig`
  (:mod:`.model`); :class:`MAEConfig`, :class:`MaskConfig` (:mod:`.mae`); :class:`LossConfig` (:mod:`.loss`); :class:`DataConfig`,
  :class:`OptimConfig`, :class:`TrainConfig`, :class:`RefineConfig` (:mod:`.training`);
- :mod:`.fields`: the one validator set and the generic table behaviour they share.
"""

from __future__ import annotations

from .loss import SEG_LOSSES, LossConfig
from .mae import MAE_CPU_SMALL, MAE_TINY, MASK_MODES, MAEConfig, MaskConfig
from .model import (
    BEV_SOURCES,
    CPU_SMALL,
    FUSION_MODES,
    TINY,
    VARIANTS,
    CameraConfig,
    LidarConfig,
    ModelConfig,
    ObservedConfig,
)
from .run import BASE_SECTIONS, SECTIONS, RunConfig, differing_keys, load_config, read_toml, to_toml
from .training import DEVICES, REFINE_INPUTS, DataConfig, OptimConfig, RefineConfig, TrainConfig

__all__ = [
    "BASE_SECTIONS",
    "BEV_SOURCES",
    "CPU_SMALL",
    "DEVICES",
    "FUSION_MODES",
    "MAE_CPU_SMALL",
    "MAE_TINY",
    "MASK_MODES",
    "REFINE_INPUTS",
    "SECTIONS",
    "SEG_LOSSES",
    "TINY",
    "VARIANTS",
    "CameraConfig",
    "DataConfig",
    "LidarConfig",
    "LossConfig",
    "MAEConfig",
    "MaskConfig",
    "ModelConfig",
    "ObservedConfig",
    "OptimConfig",
    "RefineConfig",
    "RunConfig",
    "TrainConfig",
    "differing_keys",
    "load_config",
    "read_toml",
    "to_toml",
]
