"""Distributed training helpers: the process group from ``torchrun``'s environment, object collectives,
and batch-norm statistics synchronised across processes on any device.

``torchrun --nproc-per-node N -m pmapnet train ...`` sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``;
:func:`init` joins the group (``nccl`` on CUDA, ``gloo`` on CPU). Without those variables everything
here is a no-op for one process.

Why batch norm is synchronised: with per-process batch statistics an N-process run normalises each
sample by the statistics of its process's B/N samples, not of the global batch of B, so it differs from
the one-process run by more than float noise. On CUDA, :class:`torch.nn.SyncBatchNorm` fixes that; it
refuses CPU tensors, so on CPU (``gloo``) :class:`SyncBatchNorm2d` does the same: it all-reduces the
per-channel count, sum and sum of squares (in float64) with an autograd-aware all-reduce, so forward and
backward are those of one batch-norm over the global batch.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistContext:
    """This process's place in the run: ``rank`` of ``world_size``, ``local_rank`` on its node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes files and prints progress."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def env_world_size() -> int:
    """WORLD_SIZE from torchrun's environment (1 without it)."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        return 1


def env_rank() -> int:
    """RANK from torchrun's environment (0 without it)."""
    try:
        return max(0, int(os.environ.get("RANK", "0")))
    except ValueError:
        return 0


def init(device_type: str) -> DistContext:
    """Join the process group torchrun describes (``nccl`` for ``cuda``, else ``gloo``); one process: no-op."""
    world = env_world_size()
    if world <= 1:
        return DistContext()
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if not dist.is_initialized():
        if device_type == "cuda":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend)
    return DistContext(rank, world, local_rank, backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (if this module joined one)."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def all_gather_objects(ctx: DistContext, obj: Any) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order; one process: ``[obj]``."""
    if not ctx.distributed:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def merged(ctx: DistContext, accumulator: Any) -> Any:
    """An accumulator with every rank's counts (its ``merge``); one process: ``accumulator`` itself."""
    gathered = all_gather_objects(ctx, accumulator)
    total = gathered[0]
    for other in gathered[1:]:
        total.merge(other)
    return total


class SyncBatchNorm2d(nn.BatchNorm2d):
    """Batch norm whose training statistics are those of the global batch over all processes (any device).

    Same parameters and buffers as :class:`torch.nn.BatchNorm2d` (state dicts are interchangeable); in
    eval mode, or without a process group, it is exactly ``BatchNorm2d``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        c = x.shape[1]
        x64 = x.double()
        count = torch.full((1,), x.numel() / c, dtype=torch.float64, device=x.device)
        stats = torch.cat([count, x64.sum(dim=(0, 2, 3)), (x64 * x64).sum(dim=(0, 2, 3))])
        with warnings.catch_warnings():
            # torch 2.13 deprecates it in favour of the functional collectives; it is the all-reduce whose
            # gradient flows back to every rank, which this needs, so it stays, without the per-step warning
            warnings.filterwarnings("ignore", message=r".*all_reduce is deprecated")
            stats = all_reduce(stats)  # sum over ranks, gradients flow back to every rank
        n = stats[0]
        mean = stats[1 : c + 1] / n
        var = (stats[c + 1 :] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                tracked = self.num_batches_tracked
                if tracked is not None:
                    tracked.add_(1)
                factor = (
                    self.momentum if self.momentum is not None else 1.0 / float(tracked if tracked is not None else 1)
                )
                unbiased = var * n / (n - 1).clamp_min(1.0)
                self.running_mean.mul_(1 - factor).add_(mean.to(self.running_mean.dtype), alpha=factor)
                self.running_var.mul_(1 - factor).add_(unbiased.to(self.running_var.dtype), alpha=factor)
        scale = torch.rsqrt(var + self.eps)
        y = (x64 - mean.view(1, c, 1, 1)) * scale.view(1, c, 1, 1)
        y = y.to(x.dtype)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y


def sync_batchnorm(model: nn.Module, ctx: DistContext) -> nn.Module:
    """``model`` with every BatchNorm2d synchronised across the ranks (no-op for one process).

    CUDA (``nccl``): :class:`torch.nn.SyncBatchNorm`; CPU (``gloo``): :class:`SyncBatchNorm2d`.
    """
    if not ctx.distributed:
        return model
    if ctx.backend == "nccl":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return _convert(model)


def _convert(module: nn.Module) -> nn.Module:
    if type(module) is nn.BatchNorm2d:
        new = SyncBatchNorm2d(
            module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats
        )
        # the same Parameter and buffer objects: an optimizer built before the conversion still updates them
        new._parameters = module._parameters
        new._buffers = module._buffers
        new.train(module.training)
        return new
    for name, child in list(module.named_children()):
        setattr(module, name, _convert(child))
    return module


def unused_parameters(model: nn.Module, loss: torch.Tensor) -> list[str]:
    """The names of ``model``'s trainable parameters that ``loss`` does not depend on (its autograd graph
    reaches no gradient accumulator of theirs): the heads a cache has no targets for, a part the run
    kind does not train, a head whose loss weight is 0. DDP must leave them out of its gradient reduction
    (it would wait for them forever): the training loop names them to DDP once, instead of
    ``find_unused_parameters``, which searches from the model's outputs every step (where these heads are
    used), finds nothing and prints a per-rank notice saying so."""
    reached: set[int] = set()
    seen: set[int] = set()
    stack = [loss.grad_fn] if loss.grad_fn is not None else []
    while stack:  # a walk over the graph's nodes (torch offers no public "parameters of a graph")
        node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        variable = getattr(node, "variable", None)  # AccumulateGrad: the leaf it accumulates into
        if variable is not None:
            reached.add(id(variable))
        stack.extend(child for child, _ in node.next_functions if child is not None)
    return [name for name, p in model.named_parameters() if p.requires_grad and id(p) not in reached]
