"""Oracle heads: the three head outputs a perfect model would give for a sample's targets (a cache's
``gt``, ``instances`` and ``directions``). Vectorising them measures the post-processing alone — the
upper bound of a model's vector AP under it (tests, ``benchmarks/vectorize.py``, ``docs/vectors.png``)."""

from __future__ import annotations

import numpy as np

#: logit of the target class / lit direction channels (soft-max probability ~0.9999)
ORACLE_LOGIT = 10.0


def oracle_heads(
    gt: np.ndarray,
    instances: np.ndarray,
    directions: np.ndarray,
    embedding_dim: int = 16,
    spread: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seg (1 + C, H, W), embedding (E, H, W), direction (1 + K, H, W)) float32 for one sample's ``gt``
    (C, H, W) 0/1 masks, ``instances`` (C, H, W) ids (0: none) and ``directions`` (1 + K, H, W) 0/1 planes.

    A pixel takes its highest-priority class (boundary > ped_crossing > divider, P-MapNet's GT and the
    discriminative loss's rule) and that class's instance. Segmentation: ``ORACLE_LOGIT`` on that class
    (background elsewhere); embedding: one seeded random centre per instance, 3 units apart per
    dimension on average (the loss pushes centres ``2 * delta_d`` = 6 apart), plus Gaussian noise of
    ``spread`` per dimension (the loss lets pixels lie within ``delta_v`` = 0.5 of their centre);
    direction: ``ORACLE_LOGIT`` on the lit target planes."""
    rng = np.random.default_rng(seed)
    c, h, w = gt.shape
    label = np.zeros((h, w), np.int64)
    key = np.zeros((h, w), np.int64)
    span = int(instances.max()) + 1 if instances.size else 1
    for k in range(c):  # later classes win
        on = gt[k] > 0
        label[on] = k + 1
        key[on] = (k + 1) * span + instances[k][on].astype(np.int64)
    seg = np.where(np.arange(c + 1)[:, None, None] == label[None], ORACLE_LOGIT, 0.0).astype(np.float32)
    keys, inverse = np.unique(key, return_inverse=True)
    centres = rng.normal(0.0, 3.0, (keys.size, embedding_dim)).astype(np.float32)
    centres[keys == 0] = 0.0
    embedding = centres[inverse.reshape(h, w)].transpose(2, 0, 1)
    if spread > 0:
        embedding = embedding + rng.normal(0.0, spread, embedding.shape).astype(np.float32)
    direction = np.asarray(directions, dtype=np.float32) * ORACLE_LOGIT
    return seg, np.ascontiguousarray(embedding), direction
