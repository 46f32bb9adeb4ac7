"""2-D similarity transforms about a pivot, and their weighted closed-form least-squares fit (Umeyama).

A transform maps city-frame points (metres) as ``x' = s · R(θ) · (x − c) + c + t``: rotation ``θ``
(degrees, counter-clockwise) and scale ``s`` act about the pivot ``c`` (the centre of the region
being aligned), so ``t`` is the shift at that centre and does not trade off against the rotation as a
rotation about the far-away city origin would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError

FIT_KINDS = ("none", "translation", "rigid", "similarity")


@dataclass(frozen=True)
class Similarity2D:
    """``x' = scale · R(rotation_deg) · (x − pivot) + pivot + (tx, ty)``, city frame, metres/degrees."""

    tx: float = 0.0
    ty: float = 0.0
    rotation_deg: float = 0.0
    scale: float = 1.0
    pivot: tuple[float, float] = (0.0, 0.0)

    @property
    def linear(self) -> np.ndarray:
        """The 2×2 matrix ``s · R``."""
        a = math.radians(self.rotation_deg)
        return self.scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    @property
    def matrix(self) -> np.ndarray:
        """3×3 homogeneous matrix of the transform (about the city origin)."""
        lin = self.linear
        c = np.asarray(self.pivot, dtype=float)
        out = np.eye(3)
        out[:2, :2] = lin
        out[:2, 2] = c + np.array([self.tx, self.ty]) - lin @ c
        return out

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Transform an (N, 2) array of points (a copy is returned)."""
        xy = np.asarray(xy, dtype=np.float64)
        c = np.asarray(self.pivot, dtype=float)
        return (xy - c) @ self.linear.T + c + np.array([self.tx, self.ty])

    def inverse(self) -> Similarity2D:
        """The inverse transform, about the same pivot."""
        inv_lin = np.linalg.inv(self.linear)
        t = -inv_lin @ np.array([self.tx, self.ty])
        return Similarity2D(float(t[0]), float(t[1]), -self.rotation_deg, 1.0 / self.scale, self.pivot)

    def with_pivot(self, pivot: tuple[float, float]) -> Similarity2D:
        """The same mapping expressed about another pivot."""
        m = self.matrix
        c = np.asarray(pivot, dtype=float)
        t = m[:2, :2] @ c + m[:2, 2] - c
        return Similarity2D(float(t[0]), float(t[1]), self.rotation_deg, self.scale, (float(c[0]), float(c[1])))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly parameters, with the equivalent 3×3 matrix (about the city origin)."""
        return {
            "tx_m": self.tx,
            "ty_m": self.ty,
            "rotation_deg": self.rotation_deg,
            "scale": self.scale,
            "pivot": list(self.pivot),
            "matrix": self.matrix.tolist(),
        }


def fit_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    kind: str,
    weights: np.ndarray | None = None,
    pivot: tuple[float, float] = (0.0, 0.0),
) -> Similarity2D:
    """Weighted least-squares transform of ``kind`` taking ``src`` (N, 2) onto ``dst`` (N, 2).

    ``translation``: mean offset; ``rigid``: rotation + translation (Kabsch); ``similarity``: also a
    uniform scale (Umeyama 1991). Closed form, via the SVD of the 2×2 weighted cross-covariance.
    """
    if kind not in FIT_KINDS:
        raise ConfigError(f"kind: unknown fit {kind!r}; use one of: {', '.join(FIT_KINDS)}")
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if len(src) == 0 or w.sum() <= 0 or kind == "none":
        return Similarity2D(pivot=pivot)
    w = w / w.sum()
    c = np.asarray(pivot, dtype=float)
    p, q = src - c, dst - c
    mp, mq = w @ p, w @ q
    if kind == "translation":
        t = mq - mp
        return Similarity2D(float(t[0]), float(t[1]), 0.0, 1.0, (float(c[0]), float(c[1])))
    pc, qc = p - mp, q - mq
    cov = (qc * w[:, None]).T @ pc  # sum w (q - mq)(p - mp)^T
    u, d, vt = np.linalg.svd(cov)
    flip = np.diag([1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rot = u @ flip @ vt
    scale = 1.0
    if kind == "similarity":
        var_p = float(w @ (pc**2).sum(axis=1))
        scale = float(np.trace(np.diag(d) @ flip) / var_p) if var_p > 0 else 1.0
    t = mq - scale * rot @ mp
    angle = math.degrees(math.atan2(rot[1, 0], rot[0, 0]))
    return Similarity2D(float(t[0]), float(t[1]), angle, scale, (float(c[0]), float(c[1])))
