"""Training losses (the kinds and weights are :class:`pmapnet.config.LossConfig`, ``[loss]``), as P-MapNet (HDMapNet's losses) trains, plus focal / class-weighted segmentation options.

:class:`PMapNetLoss` = ``seg_weight · seg + embed_weight · (var_weight · var + dist_weight · dist) +
direction_weight · direction``:

- **seg** (``seg = "bce"``, P-MapNet): multi-label ``BCEWithLogits(pos_weight = 2.13)`` on the 4 channels
  (bg, divider, ped_crossing, boundary), the target being [no class, gt]; mean over all elements. The
  GT classes may overlap (multi-label), as they can in sdprior's rasters; P-MapNet's GT is made disjoint
  by an overlap filter first (boundary > ped > divider), which sdprior's GT does not apply.
  ``"focal"``: the same weighted BCE times ``(1 - p_t) ** focal_gamma`` (sigmoid focal loss).
  ``"weighted-ce"``: softmax cross-entropy over the 4 channels with ``class_weights``, the label of a pixel
  being its highest-priority class (boundary > ped_crossing > divider > bg).
- **discriminative** loss on the instance embedding (De Brabandere et al.; HDMapNet's implementation):
  per sample, ``var`` = mean over instances of the mean over their pixels of
  ``relu(|e - mu_i| - delta_v)^2``, ``dist`` = sum over ordered pairs i != j of ``relu(delta_d - |mu_i - mu_j|)^2``
  / (n (n - 1)) / 2; both averaged over the batch (samples without instances count as 0). The regulariser
  term is unused, as in P-MapNet. Instances are ``batch["instances"]`` (B, 3, H, W) ids per class; a pixel
  belongs to its highest-priority class's instance (boundary > ped > divider), as P-MapNet's GT. Fully
  vectorised over the batch and the instances (``unique`` / ``index_add``; one K × K distance matrix).
- **direction**: P-MapNet's ``BCE(softmax(direction), target)`` where the target is ``batch["directions"]``
  (B, 37, H, W; channel 0 = background) normalised over the channels (0.5 on the forward and 0.5 on the
  backward bin of a line pixel), masked to line pixels (channel 0 = 0) and divided by
  (#line pixels · 37). Computed in float32 (also under autocast).

The embedding and direction terms are skipped (0) when the batch lacks ``instances`` / ``directions``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import LossConfig
from .errors import ConfigError


def seg_target(gt: Tensor) -> Tensor:
    """(B, 4, H, W) float multi-label target [no class, divider, ped_crossing, boundary] from gt (B, 3, H, W)."""
    gt = gt.to(torch.float32)
    return torch.cat([1.0 - gt.amax(dim=1, keepdim=True), gt], dim=1)


def priority_label(gt: Tensor) -> Tensor:
    """(B, H, W) int64 label: the highest-priority class of each pixel (boundary > ped > divider), 0 = bg."""
    label = torch.zeros(gt.shape[0], *gt.shape[2:], dtype=torch.int64, device=gt.device)
    for c in range(gt.shape[1]):  # loop over the 3 classes, later ones win
        label = torch.where(gt[:, c] > 0, c + 1, label)
    return label


def seg_loss(logits: Tensor, gt: Tensor, cfg: LossConfig) -> Tensor:
    """Segmentation loss of (B, 4, H, W) logits against gt (B, 3, H, W) 0/1 (``cfg.seg`` kind)."""
    logits = logits.to(torch.float32)
    if cfg.seg == "weighted-ce":
        if len(cfg.class_weights) != logits.shape[1]:
            raise ConfigError(
                f"loss.class_weights needs {logits.shape[1]} values (bg + classes); got {len(cfg.class_weights)}"
            )
        weight = torch.tensor(cfg.class_weights, dtype=torch.float32, device=logits.device)
        return F.cross_entropy(logits, priority_label(gt), weight=weight)
    target = seg_target(gt)
    pos_weight = torch.tensor(cfg.pos_weight, dtype=torch.float32, device=logits.device)
    bce = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight, reduction="none")
    if cfg.seg == "focal":
        p = torch.sigmoid(logits)
        p_t = p * target + (1 - p) * (1 - target)
        bce = bce * (1 - p_t).pow(cfg.focal_gamma)
    return bce.mean()


def instance_keys(instances: Tensor) -> Tensor:
    """(B, H, W) int64 instance key per pixel (0 = none), unique over classes; boundary > ped > divider."""
    ids = instances.to(torch.int64)
    span = ids.amax() + 1
    key = torch.zeros(ids.shape[0], *ids.shape[2:], dtype=torch.int64, device=ids.device)
    for c in range(ids.shape[1]):  # loop over the 3 classes, later ones win
        key = torch.where(ids[:, c] > 0, c * span + ids[:, c], key)
    return key


def discriminative_loss(embedding: Tensor, instances: Tensor, delta_v: float, delta_d: float) -> tuple[Tensor, Tensor]:
    """(var, dist) discriminative loss terms of embedding (B, E, H, W) for instances (B, 3, H, W) ids."""
    b, e = embedding.shape[:2]
    key = instance_keys(instances)  # (B, H, W)
    mask = key > 0
    zero = embedding.sum() * 0.0
    if not bool(mask.any()):
        return zero, zero
    span = key.amax() + 1
    flat = (key + torch.arange(b, device=key.device)[:, None, None] * span)[mask]  # (P,)
    vectors = embedding.permute(0, 2, 3, 1)[mask].to(torch.float32)  # (P, E): instance pixels only
    instance_ids, inverse = torch.unique(flat, return_inverse=True)
    k = instance_ids.numel()
    sample = torch.div(instance_ids, span, rounding_mode="floor")  # (K,)
    counts = torch.bincount(inverse, minlength=k).to(torch.float32)
    centres = torch.zeros(k, e, device=vectors.device).index_add_(0, inverse, vectors) / counts[:, None]
    spread = torch.linalg.vector_norm(vectors - centres[inverse], dim=1)
    pull = torch.zeros(k, device=vectors.device).index_add_(0, inverse, F.relu(spread - delta_v).pow(2)) / counts
    n = torch.bincount(sample, minlength=b).to(torch.float32)  # instances per sample
    var = (pull / n[sample]).sum() / b
    diff = centres[:, None, :] - centres[None, :, :]
    distance = diff.pow(2).sum(-1).clamp_min(1e-12).sqrt()
    pair = (sample[:, None] == sample[None, :]) & ~torch.eye(k, dtype=torch.bool, device=vectors.device)
    ns = n[sample]
    norm = (ns * (ns - 1)).clamp_min(1.0)[:, None] * 2.0
    push = torch.where(pair, F.relu(delta_d - distance).pow(2) / norm, torch.zeros_like(distance))
    return var, push.sum() / b


def direction_loss(logits: Tensor, directions: Tensor) -> Tensor:
    """P-MapNet's direction loss: BCE(softmax(logits), normalised target), masked to line pixels.

    Only the line pixels (``directions[:, 0] == 0``) are gathered and evaluated (the others would be
    multiplied by 0): the same value as the dense formula at a fraction of the memory traffic.
    """
    b, n_dir, h, w = logits.shape
    sample, pixel = torch.nonzero((directions[:, 0] == 0).reshape(b, h * w), as_tuple=True)  # line pixels
    # flat NCHW offsets (P, 37): gathered with take, whose gradient keeps the logits' own layout
    offsets = (sample * (n_dir * h * w) + pixel)[:, None] + torch.arange(n_dir, device=logits.device) * (h * w)
    x = torch.take(logits.contiguous(), offsets).to(torch.float32)  # (P, 37)
    target = torch.take(directions.contiguous(), offsets).to(torch.float32)
    target = target / target.sum(dim=1, keepdim=True).clamp_min(1.0)
    log_p = F.log_softmax(x, dim=1).clamp_min(-100.0)
    log_not_p = torch.log1p(-log_p.exp().clamp_max(1.0 - 1e-7)).clamp_min(-100.0)
    bce = -(target * log_p + (1.0 - target) * log_not_p)
    return bce.sum() / (x.shape[0] * n_dir + 1e-6)


class PMapNetLoss(nn.Module):
    """The training loss (module docstring): ``forward(outputs, batch)`` → (total, {term: float})."""

    def __init__(self, cfg: LossConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or LossConfig()

    def forward(self, outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        cfg = self.cfg
        seg = seg_loss(outputs["seg"], batch["gt"], cfg)
        total = cfg.seg_weight * seg
        terms = {"seg": seg}
        if "instances" in batch and cfg.embed_weight > 0:
            var, dist = discriminative_loss(outputs["embedding"], batch["instances"], cfg.delta_v, cfg.delta_d)
            total = total + cfg.embed_weight * (cfg.var_weight * var + cfg.dist_weight * dist)
            terms.update(var=var, dist=dist)
        if "directions" in batch and cfg.direction_weight > 0:
            direction = direction_loss(outputs["direction"], batch["directions"])
            total = total + cfg.direction_weight * direction
            terms["direction"] = direction
        values = {"loss": float(total.detach())}
        values.update({name: float(term.detach()) for name, term in terms.items()})
        return total, values
