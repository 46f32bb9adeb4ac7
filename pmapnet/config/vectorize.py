"""``[vectorize]``: the post-processing that turns a model's three heads into polylines
(:class:`VectorizeConfig`; the steps are :mod:`pmapnet.vectorize`). Torch-free.

Every size is in pixels of the run's grid, as in P-MapNet (whose defaults these are where it has the
step); ``pmapnet predict --vectors`` / ``pmapnet eval --vectors`` take ``--set vectorize.KEY=VALUE``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from . import fields as f

#: how the centre line of an instance is found: ``skeleton`` (thinning of the instance mask) or ``nms``
#: (P-MapNet's directional non-maximum suppression of the class probability, then thinning)
RIDGES: tuple[str, ...] = ("skeleton", "nms")


@dataclass(frozen=True)
class VectorizeConfig(f.Table):
    """Post-processing parameters (P-MapNet's values where P-MapNet has the step).

    - ``close_px``: side of the elliptic ``MORPH_CLOSE`` kernel applied to each class mask (0: no closing);
    - ``min_area_px``: 8-connected components of a class mask with at most this many pixels are removed;
    - ``dbscan_eps`` / ``dbscan_min_samples``: DBSCAN on the StandardScaler'd instance embedding of a
      class's pixels (embedding units after scaling; pixels);
    - ``dbscan_small_px``: DBSCAN's noise pixels are clustered again with this ``min_samples``, so that an
      instance smaller than ``dbscan_min_samples`` pixels (a line reaching 1 m into the patch) is kept
      (0: not, P-MapNet's: noise is dropped);
    - ``dbscan_min_scale``: the scaler divides each embedding dimension by at least this (0: P-MapNet's
      StandardScaler exactly; see :mod:`pmapnet.vectorize.instances`);
    - ``dbscan_pool_px`` / ``dbscan_pool_tol``: pixels of a tile this size whose scaled embeddings lie
      within the tolerance of the tile's mean are clustered as one weighted point (1: no pooling, P-MapNet's
      per-pixel DBSCAN; see :mod:`pmapnet.vectorize.instances`);
    - ``dbscan_max_points``: more pooled points than this in one class (an embedding a model has not
      learnt, which pooling cannot merge) are clustered through a seeded subset of this size, with a
      warning (0: no cap; see :func:`pmapnet.vectorize.instances.capped_dbscan`);
    - ``ridge``: the centre-line pixels of an instance, ``skeleton`` or ``nms`` (see :data:`RIDGES`);
    - ``connect_px``: the largest gap (pixels) bridged between centre-line pixels of one instance, only
      along the direction head (P-MapNet's ``connect_by_direction`` step, 7); farther pieces stay separate
      polylines;
    - ``max_turn_deg``: a bridge (a link longer than a pixel step) must lie within this angle of the
      direction head's orientation at both ends;
    - ``branch_min_px``: a side branch of an instance's centre line this long (pixels, along the line)
      becomes a polyline of its own; shorter ones (thinning spurs) are dropped;
    - ``join_px``: pieces of one instance whose facing ends are at most this far apart inside the patch
      (not on its border) are chained into one polyline (a line cut by another class's pixels; 0: never);
    - ``cover_join_px``: such ends farther apart than ``join_px`` are still chained (and a line's own two
      ends closed into a ring) when at least ``cover_fraction`` of the straight gap lies on pixels of some
      class and the gap is at most this long: the line is hidden there by the arg-max, not absent
      (:mod:`pmapnet.vectorize.cover`; 0: never);
    - ``cover_fraction``: see ``cover_join_px``;
    - ``min_length_px``: polylines shorter than this (pixels, along the line) are dropped;
    - ``simplify_px``: Douglas-Peucker tolerance of the output polylines (pixels; 0: every pixel kept).
    """

    TABLE: ClassVar[str] = "vectorize"

    close_px: int = 5
    min_area_px: int = 100
    dbscan_eps: float = 1.5
    dbscan_min_samples: int = 50
    dbscan_min_scale: float = 1.0
    dbscan_small_px: int = 10
    dbscan_pool_px: int = 8
    dbscan_pool_tol: float = 0.75
    dbscan_max_points: int = 4000
    ridge: str = "skeleton"
    connect_px: float = 7.0
    max_turn_deg: float = 30.0
    branch_min_px: float = 10.0
    join_px: float = 30.0
    cover_join_px: float = 80.0
    cover_fraction: float = 0.9
    min_length_px: float = 5.0
    simplify_px: float = 1.0

    def __post_init__(self) -> None:
        f.setfield(self, "close_px", f.non_negative_int(self, "close_px"))
        f.setfield(self, "min_area_px", f.non_negative_int(self, "min_area_px"))
        f.setfield(self, "dbscan_eps", f.positive_float(self, "dbscan_eps"))
        f.setfield(self, "dbscan_min_samples", f.positive_int(self, "dbscan_min_samples"))
        f.setfield(self, "dbscan_small_px", f.non_negative_int(self, "dbscan_small_px"))
        f.setfield(self, "dbscan_min_scale", f.non_negative_float(self, "dbscan_min_scale"))
        f.setfield(self, "dbscan_pool_px", f.positive_int(self, "dbscan_pool_px"))
        f.setfield(self, "dbscan_pool_tol", f.non_negative_float(self, "dbscan_pool_tol"))
        f.setfield(self, "dbscan_max_points", f.non_negative_int(self, "dbscan_max_points"))
        f.choice(self, "ridge", RIDGES)
        f.setfield(self, "connect_px", f.float_in(self, "connect_px", 1.5))
        f.setfield(self, "max_turn_deg", f.float_in(self, "max_turn_deg", 0.0, 90.0))
        f.setfield(self, "cover_fraction", f.float_in(self, "cover_fraction", 0.0, 1.0))
        for name in ("branch_min_px", "join_px", "cover_join_px", "min_length_px", "simplify_px"):
            f.setfield(self, name, f.non_negative_float(self, name))
