"""Vector maps: one element per row (sample id, class, score for predictions, ego-frame LineString, the same
line in the city frame), stored as GeoParquet. Torch-free.

- :mod:`sdprior.vectors.schema`: the columns, :data:`VECTOR_CLASSES`, :func:`check_vectors`;
- :mod:`sdprior.vectors.io`: :func:`vectors_frame`, :func:`write_vectors`, :func:`read_vectors`;
- :mod:`sdprior.vectors.gt`: :func:`gt_vectors`, ground truth from an HD map's own polylines.

Evaluation under MapTR's and P-MapNet's protocols: :func:`sdprior.metrics.vector_eval.evaluate_vectors`.
"""

from .gt import clipped_ego_lines, gt_vectors, patch_box
from .io import Element, ego_to_city, frame_role, read_vectors, vectors_frame, write_vectors
from .schema import (
    CITY,
    CLASS,
    GEOMETRY,
    GEOMETRY_CITY,
    SAMPLE_ID,
    SCORE,
    VECTOR_CLASSES,
    VECTORS_ATTR,
    check_vectors,
    sample_order,
)

__all__ = [
    "CITY",
    "CLASS",
    "GEOMETRY",
    "GEOMETRY_CITY",
    "SAMPLE_ID",
    "SCORE",
    "VECTORS_ATTR",
    "VECTOR_CLASSES",
    "Element",
    "check_vectors",
    "clipped_ego_lines",
    "ego_to_city",
    "frame_role",
    "gt_vectors",
    "patch_box",
    "read_vectors",
    "sample_order",
    "vectors_frame",
    "write_vectors",
]
