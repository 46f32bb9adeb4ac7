"""How a model's outputs are scored: the saved prediction form (:func:`predictions`), the masked-area IoU
of MAE pre-training (:class:`MaskedAreaIoU`), and :class:`Scores`, the named accumulators a run kind
scores in validation and in ``pmapnet eval`` (one pass, merged over distributed ranks).

The prediction rule is sdprior's: arg-max over the 4 channels (background, divider, ped_crossing,
boundary), background first; IoU, IoU by band and AP are :class:`sdprior.metrics.Evaluator`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from sdprior.classes import CLASSES


def predictions(seg_logits: torch.Tensor) -> np.ndarray:
    """The saved prediction form of (B, 4, H, W) segmentation logits: soft-max probabilities over
    (background, divider, ped_crossing, boundary) as float16 numpy (``pmapnet predict``'s ``pred.npy``)."""
    return torch.softmax(seg_logits.float(), dim=1).to(torch.float16).cpu().numpy()


class MaskedAreaIoU:
    """IoU of a reconstruction over the masked area (MAE pre-training): for class ``c``, intersection and
    union of the arg-max prediction (background first, sdprior's rule) and the GT, counted over the pixels
    whose ``c`` channel the mask zeroed (``masked[:, 1 + c]``), pooled over the set like sdprior's IoU.
    ``fraction``: the masked share of each class channel's pixels. Picklable; :meth:`merge` adds another
    rank's counts."""

    def __init__(self) -> None:
        n = len(CLASSES)
        self.inter = np.zeros(n, np.int64)
        self.union = np.zeros(n, np.int64)
        self.masked = np.zeros(n, np.int64)
        self.total = 0

    def update(self, seg_logits: torch.Tensor, gt: torch.Tensor, masked: torch.Tensor) -> None:
        """``seg_logits`` (B, 4, H, W), ``gt`` (B, 3, H, W) 0/1, ``masked`` (B, 4, H, W) bool (or 0/1)."""
        label = seg_logits.argmax(dim=1, keepdim=True)  # (B, 1, H, W), 0 = background
        classes = torch.arange(1, len(CLASSES) + 1, device=label.device).view(1, -1, 1, 1)
        pred, truth, area = label == classes, gt.to(label.device) > 0.5, masked[:, 1:].to(label.device).bool()
        self.inter += ((pred & truth) & area).sum(dim=(0, 2, 3)).cpu().numpy()
        self.union += ((pred | truth) & area).sum(dim=(0, 2, 3)).cpu().numpy()
        self.masked += area.sum(dim=(0, 2, 3)).cpu().numpy()
        self.total += int(label.numel())

    def merge(self, other: MaskedAreaIoU) -> None:
        self.inter += other.inter
        self.union += other.union
        self.masked += other.masked
        self.total += other.total

    def result(self) -> dict[str, Any]:
        """``{"iou": {class: IoU or None}, "miou": mean of the defined ones or None, "fraction": {class: share}}``."""
        iou = {c: (float(self.inter[i] / self.union[i]) if self.union[i] else None) for i, c in enumerate(CLASSES)}
        defined = [v for v in iou.values() if v is not None]
        fraction = {c: (float(self.masked[i] / self.total) if self.total else None) for i, c in enumerate(CLASSES)}
        return {"iou": iou, "miou": sum(defined) / len(defined) if defined else None, "fraction": fraction}


class Part(Protocol):
    """One named score of :class:`Scores`: picklable, mergeable."""

    def update(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gt: np.ndarray) -> None: ...

    def merge(self, other: Any) -> None: ...

    def result(self) -> dict[str, Any]: ...


@dataclass
class PredictionScore:
    """sdprior's Evaluator on the soft-max prediction of the segmentation output ``output``."""

    output: str
    evaluator: Any

    def update(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gt: np.ndarray) -> None:
        self.evaluator.update(predictions(outputs[self.output]), gt)

    def merge(self, other: PredictionScore) -> None:
        self.evaluator.merge(other.evaluator)

    def result(self) -> dict[str, Any]:
        return self.evaluator.result()


@dataclass
class MaskedInputScore:
    """sdprior's Evaluator on the masked input of MAE pre-training (``outputs["input"]``, 4 channels)
    scored as a prediction: the baseline that a reconstruction must beat."""

    evaluator: Any

    def update(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gt: np.ndarray) -> None:
        self.evaluator.update(outputs["input"].float().cpu().numpy(), gt)  # arg-max, background first

    def merge(self, other: MaskedInputScore) -> None:
        self.evaluator.merge(other.evaluator)

    def result(self) -> dict[str, Any]:
        return self.evaluator.result()


@dataclass
class MaskedAreaScore:
    """:class:`MaskedAreaIoU` of the reconstruction ``outputs["seg"]`` over ``outputs["masked"]``."""

    iou: MaskedAreaIoU

    def update(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gt: np.ndarray) -> None:
        self.iou.update(outputs["seg"].float(), batch["gt"], outputs["masked"])

    def merge(self, other: MaskedAreaScore) -> None:
        self.iou.merge(other.iou)

    def result(self) -> dict[str, Any]:
        return self.iou.result()


class Scores:
    """Named scores of one pass (``{"": ..., "S": ...}``): :meth:`update` with each batch's outputs;
    :meth:`parts` for merging across ranks; :meth:`results` ``{name: result}``."""

    def __init__(self, parts: dict[str, Part]) -> None:
        self._parts = dict(parts)

    @property
    def parts(self) -> dict[str, Part]:
        return self._parts

    def update(self, outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> None:
        gt = batch["gt"].to(torch.uint8).cpu().numpy()
        for part in self._parts.values():
            part.update(outputs, batch, gt)

    def results(self) -> dict[str, dict[str, Any]]:
        return {name: part.result() for name, part in self._parts.items()}


def evaluator(grid: Any, ap: bool = False, realism: bool = False) -> Any:
    """sdprior's Evaluator with its defaults (what ``sdprior eval-rasters`` runs)."""
    from sdprior.metrics import Evaluator

    return Evaluator(grid, ap=ap, realism=realism)
