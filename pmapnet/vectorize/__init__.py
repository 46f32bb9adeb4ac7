"""Post-processing: a model's three heads → vector map elements (class, polyline, score).

The HDMapNet/P-MapNet way (``tools/postprocess/vectorize.py``, ``cluster.py``, ``connect.py``), per
sample and class: soft-max segmentation → arg-max mask → ``MORPH_CLOSE`` (5×5 ellipse) → 8-connected
components of ≤ 100 px removed → DBSCAN (eps 1.5, min_samples 50) on the StandardScaler'd instance
embedding (:mod:`.instances`); centre lines by thinning or P-MapNet's directional NMS
(:mod:`.centreline`); pixels ordered into polylines along the direction head (:mod:`.trace`);
confidence = mean class probability. What differs from P-MapNet's code, and why:

- no fixed canvas and no uint8 ids: any grid, any number of instances (int32 ids);
- an instance in several pieces (a line clipped by the patch, or broken) gives one polyline per piece,
  each with its own score, where P-MapNet's walk keeps what it reaches from a random pixel;
- deterministic: no random start pixel; side branches and rings are kept (P-MapNet's walk stops at both);
- class masks may overlap after closing: each class keeps its own instance map;
- what the arg-max hides is given back (:mod:`.cover`): a line end that runs into another class's
  pixels goes on under them (a ped crossing's sides reach the curb), gaps covered by other classes are
  bridged and rings closed across them; instances smaller than DBSCAN's ``min_samples`` are clustered
  in a second pass, and one too short to thin becomes a segment along its pixels.

Parameters: :class:`pmapnet.config.vectorize.VectorizeConfig` (``[vectorize]``). Torch-free: heads are
numpy arrays (:func:`vectorize_outputs` takes a batch of tensors).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sdprior.grid import EgoGrid

from ..config.vectorize import VectorizeConfig
from .pipeline import VectorElement, vectorize_heads

__all__ = ["VectorElement", "VectorizeConfig", "vectorize_heads", "vectorize_outputs"]


def vectorize_outputs(
    outputs: dict[str, Any], grid: EgoGrid, cfg: VectorizeConfig | None = None, prefix: str = ""
) -> list[list[VectorElement]]:
    """Per sample of a batch, :func:`vectorize_heads` of a model's outputs (``seg``, ``embedding``,
    ``direction``: (B, ., H, W) tensors or arrays; ``prefix`` selects e.g. a refine run's ``sd_`` heads)."""

    def array(key: str) -> np.ndarray:
        value = outputs[prefix + key]
        if hasattr(value, "detach"):
            value = value.detach().float().cpu().numpy()
        return np.asarray(value, dtype=np.float32)

    seg, embedding, direction = array("seg"), array("embedding"), array("direction")
    return [vectorize_heads(seg[b], embedding[b], direction[b], grid, cfg) for b in range(seg.shape[0])]
