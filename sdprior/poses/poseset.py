"""A set of ego poses with the city and sample id of each row, and the protocol every pose reader follows."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

from ..errors import PoseError
from .check import as_poses

#: the key a reader names its samples by (nuScenes: sample token ``str``; Argoverse 2: timestamp ``int`` ns)
KeyT_contra = TypeVar("KeyT_contra", contravariant=True)


def default_sample_ids(n: int, prefix: str = "pose") -> list[str]:
    """Sample ids for poses that come without any: ``pose0``, ``pose1``, ..."""
    return [f"{prefix}{i}" for i in range(n)]


@dataclass
class PoseSet:
    """Ego poses, city frame: ``poses`` (N, 3) float64 = x east (m), y north (m), yaw (degrees CCW from east).

    ``cities[i]`` is the city / map name of row i where the source tells it (a nuScenes location such
    as ``boston-seaport``, an AV2 city code such as ``PIT``), else ``None``. ``sample_ids[i]`` names row
    i (nuScenes sample token, ``<log_id>_<timestamp_ns>`` for AV2, ``pose<i>`` when the source has none).
    """

    poses: np.ndarray
    cities: list[str | None] = field(default_factory=list)
    sample_ids: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        poses = as_poses(self.poses)
        n = len(poses)
        self.poses = poses
        self.cities = list(self.cities) if len(self.cities) else [None] * n
        self.sample_ids = [str(s) for s in self.sample_ids] if len(self.sample_ids) else default_sample_ids(n)
        if len(self.cities) != n or len(self.sample_ids) != n:
            raise PoseError(
                f"{n} poses but {len(self.cities)} cities and {len(self.sample_ids)} sample ids: need one of each per pose"
            )

    def __len__(self) -> int:
        return len(self.poses)

    def unique_cities(self) -> list[str]:
        """The distinct known cities of the rows, sorted (rows without a city are left out)."""
        return sorted({c for c in self.cities if c is not None})

    @classmethod
    def concatenate(cls, parts: Sequence[PoseSet]) -> PoseSet:
        """Rows of several pose sets, in order."""
        if not parts:
            return cls(np.zeros((0, 3)))
        return cls(
            np.concatenate([p.poses for p in parts]),
            [c for p in parts for c in p.cities],
            [s for p in parts for s in p.sample_ids],
        )

    def __repr__(self) -> str:
        cities = ", ".join(self.unique_cities()) or "unknown city"
        return f"PoseSet({len(self)} poses, {cities})"


@runtime_checkable
class PoseSource(Protocol[KeyT_contra]):
    """A dataset reader's samples: :class:`~sdprior.poses.nuscenes.NuScenesPoses` (keys: sample tokens) and
    :class:`~sdprior.poses.av2.AV2Log` (keys: timestamps, int ns) both follow it.

    ``len(source)`` samples, named ``source.sample_ids()`` in the reader's order; ``poses_at(keys)`` their
    (N, 3) city-frame poses (x, y metres, yaw degrees); ``pose_set(keys)`` a :class:`PoseSet` with the
    city and id of each row (``None``: every sample). Unknown keys raise :class:`~sdprior.errors.DatasetError`.
    """

    def __len__(self) -> int: ...

    def sample_ids(self) -> list[str]: ...

    def poses_at(self, keys: Sequence[KeyT_contra], /) -> np.ndarray: ...

    def pose_set(self, keys: Sequence[KeyT_contra] | None = None, /) -> PoseSet: ...


def as_pose_set(
    poses: PoseSet | npt.ArrayLike,
    cities: Sequence[str | None] | None = None,
    sample_ids: Sequence[str] | None = None,
) -> PoseSet:
    """A :class:`PoseSet` from an (N, 3) or (3,) array-like (CPU torch tensors work via ``np.asarray``)."""
    if isinstance(poses, PoseSet):
        return poses
    return PoseSet(as_poses(poses), list(cities or []), list(sample_ids or []))
