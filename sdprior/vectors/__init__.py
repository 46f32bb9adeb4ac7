"""Vector maps: one element per row (sample id, class, score for predictions, ego-frame LineString, the same
line in the city frame), stored as GeoParquet. Torch-free.

- :mod:`sdprior.vectors.schema`: the columns, :data:`VECTOR_CLASSES`, :func:`check_vectors`;
- :mod:`sdprior.vectors.io`: :func:`vectors_frame`, :func:`write_vectors`, :func:`read_vectors`;
- :mod:`sdprior.vectors.gt`: :func:`gt_vectors`, ground truth from an HD map's own polylines (:func:`cache_gt_vectors`: a cache's);
- :mod:`sdprior.vectors.sd`: SD-map patches as vectors with OSM attributes (:func:`sd_patch_vectors`), their
  token batch (:func:`sd_tokens`) and pose perturbation (:func:`perturb_points`); the vocabulary.

Evaluation under MapTR's and P-MapNet's protocols: :func:`sdprior.metrics.vector_eval.evaluate_vectors`.
"""

from .gt import cache_gt_vectors, clipped_ego_lines, gt_vectors, patch_box
from .io import Element, ego_to_city, frame_role, read_vectors, vectors_frame, write_vectors
from .schema import (
    CITY,
    CLASS,
    GEOMETRY,
    GEOMETRY_CITY,
    SAMPLE_ID,
    SCORE,
    SD_CLASSES,
    VECTOR_CLASSES,
    VECTORS_ATTR,
    check_vectors,
    sample_order,
)
from .sd import (
    SD_ATTRIBUTES,
    SD_VOCABULARY,
    SD_VOCABULARY_VERSION,
    SDPatch,
    SDTokens,
    perturb_points,
    perturb_vectors,
    sd_patch_vectors,
    sd_tokens,
)

__all__ = [
    "CITY",
    "CLASS",
    "GEOMETRY",
    "GEOMETRY_CITY",
    "SAMPLE_ID",
    "SCORE",
    "SD_ATTRIBUTES",
    "SD_CLASSES",
    "SD_VOCABULARY",
    "SD_VOCABULARY_VERSION",
    "VECTORS_ATTR",
    "VECTOR_CLASSES",
    "Element",
    "SDPatch",
    "SDTokens",
    "cache_gt_vectors",
    "check_vectors",
    "clipped_ego_lines",
    "ego_to_city",
    "frame_role",
    "gt_vectors",
    "patch_box",
    "perturb_points",
    "perturb_vectors",
    "read_vectors",
    "sample_order",
    "sd_patch_vectors",
    "sd_tokens",
    "vectors_frame",
    "write_vectors",
]
