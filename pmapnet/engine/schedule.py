"""The learning-rate warm-up (``optim.warmup_steps``, ``optim.warmup_start_factor``) on top of the StepLR
schedule.

StepLR (stepped once per epoch) owns each parameter group's ``lr``, and its state is what a checkpoint
saves. The warm-up multiplies that ``lr`` by :func:`warmup_factor` of the step for the optimiser step
only (:func:`warmed_up`) and puts StepLR's value back right after, so StepLR's chained updates, the saved
optimiser state and a resumed run see the schedule unchanged: the factor is a function of the step count
alone, hence exact across ``--resume``. With ``warmup_steps = 0`` nothing is touched.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


def warmup_factor(step: int, warmup_steps: int, start_factor: float = 0.0) -> float:
    """The multiplier of the learning rate of optimiser step ``step`` (1-based): ``start_factor + (1 -
    start_factor) * step / warmup_steps`` while ``step < warmup_steps``, else 1 (so step 1 of a warm-up
    from 0 takes ``lr / warmup_steps`` and step ``warmup_steps`` the full ``lr``)."""
    if warmup_steps <= 0 or step >= warmup_steps:
        return 1.0
    return start_factor + (1.0 - start_factor) * max(step, 0) / warmup_steps


@contextlib.contextmanager
def warmed_up(optimizer: torch.optim.Optimizer, factor: float) -> Iterator[None]:
    """Every parameter group's ``lr`` times ``factor`` inside the block (the optimiser step), restored after."""
    if factor == 1.0:
        yield
        return
    saved = [group["lr"] for group in optimizer.param_groups]
    for group, lr in zip(optimizer.param_groups, saved):
        group["lr"] = lr * factor
    try:
        yield
    finally:
        for group, lr in zip(optimizer.param_groups, saved):
            group["lr"] = lr
