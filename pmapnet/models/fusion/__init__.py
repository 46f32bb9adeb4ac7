"""SD fusion modes (:class:`Fusion`): the built-ins of :data:`pmapnet.registry.FUSIONS` — ``none``,
``concat``, ``cnn-concat``, ``cross-attn`` (one module each) — and :func:`make_fusion`, which builds a
built-in or a plug-in (``module:Class``) from a model config. :mod:`.blocks` holds the layers they share.
"""

from __future__ import annotations

from ... import registry
from ...config import ModelConfig
from ...errors import PluginError
from .base import Fusion


def fusion_class(name: str) -> type[Fusion]:
    """The :class:`Fusion` subclass ``name`` refers to (built-in name or ``module:Class``)."""
    cls = registry.resolve(registry.FUSIONS, name)
    if not (isinstance(cls, type) and issubclass(cls, Fusion)):
        raise PluginError(f"fusion {name!r} is not a subclass of pmapnet.models.fusion.Fusion")
    return cls


def make_fusion(cfg: ModelConfig) -> Fusion:
    """The fusion (and decoder) named by ``cfg.fusion``."""
    return fusion_class(cfg.fusion).from_config(cfg)


__all__ = ["Fusion", "fusion_class", "make_fusion"]
