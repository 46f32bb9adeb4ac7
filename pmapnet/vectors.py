"""Vector output of a run: ``pmapnet predict --vectors`` (``OUT/vectors.parquet``) and ``pmapnet eval
--vectors`` (post-processing, then sdprior's vector AP against the cache's ground-truth vectors).

- :class:`VectorCollector` vectorises each batch of model outputs (:mod:`pmapnet.vectorize`) and keeps
  the elements per sample id, timing the post-processing per sample;
- :meth:`VectorCollector.frame` builds the GeoParquet frame of :mod:`sdprior.vectors` (``sample_id``,
  ``class``, ``score``, ``geometry`` in the ego frame; ``geometry_city`` in the city frame's CRS from the
  cache's poses and cities);
- :func:`cache_gt_vectors` is the cache's ground truth in the same schema
  (:func:`sdprior.vectors.cache_gt_vectors`: the HD maps its index records per sample, their own
  polylines cut to the patch); a cache built without an HD map has none (one-line
  :class:`~pmapnet.errors.DataError`).

Torch-free (the heads may be tensors; they are converted).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from sdprior.errors import first_line
from sdprior.grid import EgoGrid

from .config.vectorize import VectorizeConfig
from .errors import ConfigError, DataError
from .vectorize import vectorize_outputs

#: the file ``pmapnet predict --vectors`` writes in its output directory
VECTORS_FILE = "vectors.parquet"


def vectorize_config(assignments: Sequence[tuple[str, Any]] | None) -> VectorizeConfig:
    """The ``[vectorize]`` table with ``--set vectorize.KEY=VALUE`` assignments over P-MapNet's defaults
    (a key outside ``vectorize.`` is refused: eval and predict set no training key)."""
    changes: dict[str, Any] = {}
    for key, value in assignments or ():
        table, _, name = key.partition(".")
        if table != "vectorize" or not name or "." in name:
            raise ConfigError(f"--set {key}: eval and predict take vectorize.KEY=VALUE keys only", key=key)
        changes[name] = value
    return VectorizeConfig.from_dict(changes)


class VectorCollector:
    """The vector elements of a pass, per sample id: :meth:`update` with each batch; ``prefix`` picks the
    heads (``""``: the run's final prediction; a refine run's S heads are ``sd_``)."""

    def __init__(self, grid: EgoGrid, cfg: VectorizeConfig, sample_ids: Sequence[str], prefix: str = "") -> None:
        self.grid, self.cfg, self.prefix = grid, cfg, prefix
        self.sample_ids = list(sample_ids)
        self.elements: dict[str, list[tuple[str, np.ndarray, float]]] = {}
        self.seconds: list[float] = []

    def update(self, outputs: dict[str, Any], batch: dict[str, Any]) -> list[list[tuple[str, np.ndarray, float]]]:
        """Vectorise a batch (``batch["index"]``: the samples' cache indices); returns its elements per sample."""
        out = []
        indices = [int(i) for i in batch["index"]]
        for b, index in enumerate(indices):
            one = {k: outputs[self.prefix + k][b : b + 1] for k in ("seg", "embedding", "direction")}
            start = time.perf_counter()
            elements = vectorize_outputs(one, self.grid, self.cfg)[0]
            self.seconds.append(time.perf_counter() - start)
            rows = [(e.cls, e.points, e.score) for e in elements]
            self.elements[self.sample_ids[index]] = rows
            out.append(rows)
        return out

    def timing(self) -> dict[str, Any]:
        """Post-processing time per sample (median and max, milliseconds) and the number of elements."""
        ms = [1000.0 * s for s in self.seconds]
        return {
            "samples": len(ms),
            "elements": sum(len(v) for v in self.elements.values()),
            "ms_per_sample_median": statistics.median(ms) if ms else None,
            "ms_per_sample_max": max(ms) if ms else None,
        }

    def frame(self, cache: Any, only: Sequence[str] | None = None) -> Any:
        """The prediction frame (schema :mod:`sdprior.vectors`) of the collected samples in cache order
        (``only``: these sample ids), with ``geometry_city`` from the cache's poses and cities."""
        from sdprior.vectors import vectors_frame

        keep = set(only) if only is not None else None
        order = [s for s in self.sample_ids if s in self.elements and (keep is None or s in keep)]
        poses, cities = _poses_and_cities(cache)
        return vectors_frame(
            {s: self.elements[s] for s in order},
            role="pred",
            poses={s: poses[s] for s in order},
            cities={s: cities[s] for s in order},
            range_m=self.grid.range_m,
        )


def _poses_and_cities(cache: Any) -> tuple[dict[str, tuple[float, float, float]], dict[str, str | None]]:
    poses = {sid: tuple(float(v) for v in pose) for sid, pose in zip(cache.sample_ids, cache.poses)}
    cities = {sid: (city or None) for sid, city in zip(cache.sample_ids, cache.cities)}
    return poses, cities  # type: ignore[return-value]


def cache_gt_vectors(cache: Any, grid: EgoGrid) -> Any:
    """The cache's ground-truth vectors on ``grid``'s patch (:func:`sdprior.vectors.cache_gt_vectors`); a
    cache without HD map is a one-line :class:`~pmapnet.errors.DataError`."""
    from sdprior.errors import CacheError
    from sdprior.vectors import cache_gt_vectors as gt_of_cache

    try:
        return gt_of_cache(cache, grid)
    except CacheError as exc:
        raise DataError(f"{first_line(exc)}; --vectors has nothing to score against") from None


def score_vectors(
    collector: VectorCollector,
    cache: Any,
    protocol: str,
    range_m: Sequence[float] | None = None,
    out: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """``evaluate_vectors`` of the collected predictions against :func:`cache_gt_vectors` under
    ``protocol`` on the run's patch (``range_m``: another one), over the samples with ground truth;
    plus ``postprocess`` (:meth:`VectorCollector.timing`) and ``vectorize`` (the parameters). ``out``:
    also write the scored predictions there (GeoParquet; named in the result as ``file``)."""
    from sdprior.metrics.vector_eval import evaluate_vectors
    from sdprior.vectors import write_vectors

    gt = cache_gt_vectors(cache, collector.grid)
    with_gt = [s for s, src in zip(cache.sample_ids, cache.hd_sources) if src is not None]
    pred = collector.frame(cache, only=with_gt)
    result = evaluate_vectors(pred, gt, protocol=protocol, range_m=tuple(range_m or collector.grid.range_m))
    result["postprocess"] = collector.timing()
    result["vectorize"] = collector.cfg.to_dict()
    if out is not None:
        result["file"] = str(write_vectors(out, pred))
    return result


def draw_elements(
    tile: np.ndarray,
    elements: Sequence[tuple[str, np.ndarray, float]],
    grid: EgoGrid,
    scale: int,
    dim: float = 0.45,
) -> np.ndarray:
    """``tile`` (a :func:`sdprior.raster.png.render_sample` picture at ``scale``: left (+y) up) dimmed by
    ``dim``, with the elements drawn over it in their class colours
    (:data:`sdprior.raster.colours.HD_CLASS_BGR`), vertices as dots."""
    import cv2

    from sdprior.raster.colours import HD_CLASS_BGR

    out = (tile.astype(np.float32) * dim).astype(np.uint8)
    h = grid.height * scale
    width = max(1, (scale + 1) // 2)
    for cls, points, _ in elements:
        px = grid.ego_to_pixel(points) * scale
        pts = np.round(np.column_stack([px[:, 0], h - px[:, 1]])).astype(np.int32)
        colour = HD_CLASS_BGR[cls]
        cv2.polylines(out, [pts], False, colour, width, cv2.LINE_AA)
        for p in pts:
            cv2.circle(out, (int(p[0]), int(p[1])), width + 1, colour, -1, cv2.LINE_AA)
    return out


def eval_collector(run: Any, dataset: Any, protocol: str, vectorize: VectorizeConfig | None) -> VectorCollector:
    """The collector of ``pmapnet eval --vectors``, after the checks that need no pass: a kind that
    predicts a map (not MAE pre-training), a known ``protocol``, a cache with an HD map source."""
    from sdprior.metrics.vector_eval import PROTOCOLS

    from .errors import RunError

    if not run.kind.predicts:
        raise RunError(f"{run.run_dir} is a {run.kind.name} run: it predicts no map to vectorise (--vectors)")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol: unknown {protocol!r}; use one of {', '.join(PROTOCOLS)}", key="protocol")
    if not any(dataset.cache.hd_sources):
        raise DataError(
            f"cache {dataset.cache.path} has no HD map source (built without --hdmap): there are no "
            "ground-truth vectors to score --vectors against"
        )
    return VectorCollector(run.grid, vectorize or VectorizeConfig(), dataset.cache.sample_ids)
