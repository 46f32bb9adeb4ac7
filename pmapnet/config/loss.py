"""``[loss]``: the loss kinds and weights (:class:`LossConfig`; the losses are :mod:`pmapnet.losses`). Torch-free."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from . import fields as f

#: segmentation loss kinds
SEG_LOSSES: tuple[str, ...] = ("bce", "focal", "weighted-ce")


@dataclass(frozen=True)
class LossConfig(f.Table):
    """Loss kinds and weights (P-MapNet's values by default); see :mod:`pmapnet.losses` for the terms.

    ``seg``: ``bce`` (P-MapNet: multi-label BCE with ``pos_weight``), ``focal`` (times
    ``(1 - p_t) ** focal_gamma``) or ``weighted-ce`` (soft-max cross-entropy with ``class_weights``, bg
    first); ``*_weight``: the weights of the terms; ``delta_v`` / ``delta_d``: the discriminative loss's
    margins (embedding units).
    """

    TABLE: ClassVar[str] = "loss"

    seg: str = "bce"
    pos_weight: float = 2.13
    focal_gamma: float = 2.0
    class_weights: tuple[float, ...] = (1.0, 5.0, 5.0, 5.0)
    seg_weight: float = 1.0
    embed_weight: float = 1.0
    var_weight: float = 0.1
    dist_weight: float = 0.1
    delta_v: float = 0.5
    delta_d: float = 3.0
    direction_weight: float = 0.1

    def __post_init__(self) -> None:
        f.choice(self, "seg", SEG_LOSSES)
        for name in (
            "pos_weight",
            "focal_gamma",
            "seg_weight",
            "embed_weight",
            "var_weight",
            "dist_weight",
            "delta_v",
            "delta_d",
            "direction_weight",
        ):
            f.float_in(self, name, 0.0)
        weights = self.class_weights
        if isinstance(weights, (str, bytes)) or not isinstance(weights, (tuple, list)):
            raise f.fail(self, "class_weights", f"must be a list of numbers >= 0; got {weights!r}")
        f.setfield(self, "class_weights", tuple(f.float_in(self, "class_weights", 0.0, value=w) for w in weights))
