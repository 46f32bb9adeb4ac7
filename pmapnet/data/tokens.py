"""The SD polyline tokens of a sample as tensors (``model.sd_input`` tokens / both), and their batching.

A cache built with ``sdprior cache ... --sd-vectors`` gives, per sample, ``sd_points`` (P, K, 2) float32
ego-frame metres (x forward, y left), ``sd_attributes`` (P, A) int64 codes of sdprior's
``SD_ATTRIBUTES`` and ``sd_mask`` (P,) bool (True: a real token), padded to the cache's cap
(``CacheDataset.read_sd_tokens(i, offset)``; the dataset passes the offset the raster is re-drawn with
under ``noise``/``shifted``, so the tokens are cut from the same moved patch). :func:`check_tokens`
checks them and :func:`token_item` makes the item's tensors (mode ``none``: every token masked, points
and attributes zero: the ``--sd none`` diagnostic).

:func:`pad_tokens` batches them: the real tokens of each sample first (in their order), padded to the
batch's largest real-token count, so a batch never carries the cache's whole cap of padding.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from ..errors import DataError

#: the item keys of the tokens (:data:`pmapnet.models.sd_tokens.TOKEN_KEYS`)
TOKEN_KEYS = ("sd_points", "sd_attributes", "sd_mask")


def check_tokens(raw: Mapping[str, Any], what: str, vocab_sizes: Sequence[int] = ()) -> dict[str, np.ndarray]:
    """The three token arrays of ``raw`` with their shapes and (when ``vocab_sizes``) attribute ranges
    checked: a one-line DataError naming ``what`` otherwise."""
    missing = [k for k in TOKEN_KEYS if k not in raw]
    if missing:
        raise DataError(f"{what}: no SD tokens ({', '.join(missing)} missing)")
    points = np.asarray(raw["sd_points"], dtype=np.float32)
    attributes = np.asarray(raw["sd_attributes"])
    mask = np.asarray(raw["sd_mask"]).astype(bool)
    p = mask.shape[0] if mask.ndim == 1 else -1
    if (
        points.ndim != 3
        or points.shape[0] != p
        or points.shape[2] != 2
        or attributes.ndim != 2
        or attributes.shape[0] != p
    ):
        raise DataError(
            f"{what}: SD tokens must be points (P, K, 2), attributes (P, A), mask (P,); got "
            f"{points.shape}, {attributes.shape}, {mask.shape}"
        )
    if not np.issubdtype(attributes.dtype, np.integer):
        raise DataError(f"{what}: SD token attributes must be integers; got {attributes.dtype}")
    if vocab_sizes:
        if attributes.shape[1] != len(vocab_sizes):
            raise DataError(
                f"{what}: SD tokens carry {attributes.shape[1]} attributes; the model has {len(vocab_sizes)} vocabularies"
            )
        real = attributes[mask]
        if real.size and ((real < 0).any() or (real >= np.asarray(vocab_sizes)).any()):
            raise DataError(f"{what}: SD token attributes outside the vocabularies (sizes {list(vocab_sizes)})")
    if not np.isfinite(points[mask]).all():
        raise DataError(f"{what}: SD token points are not all finite")
    return {"sd_points": points, "sd_attributes": attributes.astype(np.int64), "sd_mask": mask}


def token_item(arrays: Mapping[str, np.ndarray], mode: str) -> dict[str, torch.Tensor]:
    """The item tensors of checked token arrays for SD input ``mode`` (``none``: all masked and zero)."""
    points, attributes, mask = arrays["sd_points"], arrays["sd_attributes"], arrays["sd_mask"]
    if mode == "none":
        points, attributes, mask = np.zeros_like(points), np.zeros_like(attributes), np.zeros_like(mask)
    return {
        "sd_points": torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
        "sd_attributes": torch.from_numpy(np.ascontiguousarray(attributes, dtype=np.int64)),
        "sd_mask": torch.from_numpy(np.ascontiguousarray(mask, dtype=bool)),
    }


def pad_tokens(items: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Batch the tokens of ``items``: (B, P, K, 2), (B, P, A), (B, P) bool with P the largest number of
    real tokens of a sample (real tokens first, padding masked and zero)."""
    if not items:
        raise DataError("no SD tokens to batch")
    shapes = {(tuple(it["sd_points"].shape[1:]), int(it["sd_attributes"].shape[1])) for it in items}
    if len(shapes) != 1:
        raise DataError(f"the SD tokens of a batch differ in points per token or attributes: {sorted(shapes)}")
    ((k_shape, a),) = shapes
    masks = [it["sd_mask"].to(torch.bool) for it in items]
    p = max(int(m.sum()) for m in masks)
    points = torch.zeros(len(items), p, *k_shape, dtype=torch.float32)
    attributes = torch.zeros(len(items), p, a, dtype=torch.int64)
    mask = torch.zeros(len(items), p, dtype=torch.bool)
    for i, (it, m) in enumerate(zip(items, masks)):
        n = int(m.sum())
        points[i, :n] = it["sd_points"][m]
        attributes[i, :n] = it["sd_attributes"][m]
        mask[i, :n] = True
    return {"sd_points": points, "sd_attributes": attributes, "sd_mask": mask}


def reads_tokens(model_cfg: Any) -> bool:
    """Whether a model of this ``[model]`` config reads the SD polyline tokens (sd_input tokens / both)."""
    return bool(model_cfg.uses_sd) and getattr(model_cfg, "sd_input", "raster") != "raster"
