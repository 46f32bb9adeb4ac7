"""pmapnet's models (``nn.Module`` only; configurations are :mod:`pmapnet.config`).

- :mod:`.bev`: the BEV sources (:class:`BEVSource` and the built-ins, plug-ins by ``module:Class``);
- :mod:`.fusion`: the SD fusion modes, each with its decoder (:class:`Fusion`);
- :mod:`.sd_prior`: :class:`PMapNet` = BEV source → fusion → three heads (:func:`build_model`);
- :mod:`.hd_prior`: the HD prior's masked autoencoder (:func:`build_mae`, :class:`MapMAE`), its masking,
  :class:`MAEPretrainer` and :class:`RefinedPMapNet` (S+H);
- :mod:`.decoder`, :mod:`.heads`, :mod:`.hashing`: shared layers, the head keys, counter-based noise.
"""

from __future__ import annotations

from .bev import BEVSource, CachedBEV, SDOnlyBEV, SimulatedObservation, make_bev_source
from .fusion import Fusion, make_fusion
from .hd_prior import MAEPretrainer, MapMAE, RefinedPMapNet, build_mae, mask_map, to_map_channels
from .heads import HEAD_KEYS
from .sd_prior import PMapNet, build_model

__all__ = [
    "HEAD_KEYS",
    "BEVSource",
    "CachedBEV",
    "Fusion",
    "MAEPretrainer",
    "MapMAE",
    "PMapNet",
    "RefinedPMapNet",
    "SDOnlyBEV",
    "SimulatedObservation",
    "build_mae",
    "build_model",
    "make_bev_source",
    "make_fusion",
    "mask_map",
    "to_map_channels",
]
