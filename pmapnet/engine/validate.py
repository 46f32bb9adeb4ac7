"""Validation during training: a run kind's scores (:meth:`pmapnet.runs.kinds.RunKind.scores`) over this
rank's shard of the validation set, merged over the ranks."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader

from sdprior.grid import EgoGrid

from ..devices import autocast
from ..runs.kinds import RunKind
from . import distributed as ddp

#: the epoch the per-sample draws (the observed BEV simulation, the MAE masks) use in validation,
#: ``pmapnet eval`` and ``predict``: one fixed draw, the same in every epoch's validation, that no
#: training epoch uses
EVAL_EPOCH = 1 << 20


@torch.no_grad()
def validate(
    net: nn.Module,
    loader: DataLoader,
    kind: RunKind,
    grid: EgoGrid,
    ctx: ddp.DistContext,
    device: torch.device,
    amp: bool = False,
    ap: bool = False,
) -> dict[str, Any]:
    """Validation metrics of ``net`` on ``loader`` (this rank's shard), merged over the ranks
    (:meth:`sdprior.metrics.Evaluator.merge`): ``kind.metrics`` of its scores — the ``sdprior
    eval-rasters`` JSON object (IoU only unless ``ap``) of the final prediction, plus the kind's extras
    (``"S"`` for refine, ``"masked_area"`` / ``"input"`` for MAE pre-training)."""
    was_training = net.training
    model: Any = getattr(net, "module", net)
    model.set_epoch(EVAL_EPOCH)  # the training loop sets the next epoch again
    net.eval()
    scores = kind.scores(grid, ap=ap)
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        with autocast(device, amp):
            outputs = net(batch)
        scores.update(outputs, batch)
    results = {name: ddp.merged(ctx, part).result() for name, part in scores.parts.items()}
    net.train(was_training)
    return kind.metrics(results)
