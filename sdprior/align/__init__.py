"""SD↔HD alignment: how far OSM centre lines lie from an HD map, and a robust fit that corrects it.

Modules (imported lazily, so ``import sdprior.align`` does no work):

- :mod:`~sdprior.align.core`: :func:`align` -> :class:`AlignmentReport` (statistics before/after a fit).
- :mod:`~sdprior.align.icp`: :func:`fit_icp` (trimmed / Huber ICP onto HD polylines).
- :mod:`~sdprior.align.transform`: :class:`Similarity2D`, :func:`fit_similarity` (closed-form Umeyama).
- :mod:`~sdprior.align.geometry`: sampling, nearest points, the HD region, road-centre estimate.
- :mod:`~sdprior.align.apply`: :func:`write_aligned_store` (the corrected SD store).
- :mod:`~sdprior.align.render`: :func:`render_alignment_png` (SD over HD, before and after).
"""

from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    "align": "sdprior.align.core",
    "AlignmentReport": "sdprior.align.core",
    "REFERENCES": "sdprior.align.core",
    "fit_icp": "sdprior.align.icp",
    "ROBUST_KINDS": "sdprior.align.icp",
    "Similarity2D": "sdprior.align.transform",
    "fit_similarity": "sdprior.align.transform",
    "FIT_KINDS": "sdprior.align.transform",
    "transform_sdmap": "sdprior.align.apply",
    "write_aligned_store": "sdprior.align.apply",
    "render_alignment_png": "sdprior.align.render",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
