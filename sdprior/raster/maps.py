"""What the rasterisers read from a map (:class:`SDMapLike`, :class:`HDMapLike`) and the per-map cache of
its :class:`~sdprior.geometry.SegmentIndex`.

A map's segment index is built on first use and kept in a :class:`weakref.WeakKeyDictionary` keyed by
the map object itself, so it lives exactly as long as the map does. Maps are values hashed by identity
(frozen dataclasses with ``eq=False``); an object that cannot be weakly referenced or hashed is simply
not cached (its index is rebuilt on each call).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import Protocol

import numpy as np

from ..geometry import SegmentIndex


class SDMapLike(Protocol):
    """An SD map as :func:`sdprior.rasterize` reads it (e.g. :class:`sdprior.store.SDMap`).

    ``lines``: city-frame (K, 2) polylines, metres. Optional attributes, read when present:
    ``line_category`` (one category name per line; unknown names count as ``special``) and
    ``clip_bounds`` ((xmin, ymin, xmax, ymax) city metres the map was clipped to, or ``None``).
    """

    @property
    def lines(self) -> Sequence[np.ndarray]: ...


class HDMapLike(Protocol):
    """An HD map as :func:`sdprior.rasterize_hdmap` reads it (e.g. :class:`sdprior.hdmap.HDMap`).

    ``class_lines``: {"divider", "ped_crossing", "boundary": list of (K, 2) city-frame polylines in
    metres; closed outlines repeat their first point} (a missing class counts as empty). Optional:
    ``bounds`` ((xmin, ymin, xmax, ymax) city metres the map covers).
    """

    @property
    def class_lines(self) -> Mapping[str, Sequence[np.ndarray]]: ...


# map object -> (content token, its segment index); an entry goes when its map is garbage-collected
_INDEXES: weakref.WeakKeyDictionary[object, tuple[Hashable, SegmentIndex]] = weakref.WeakKeyDictionary()


def cached_index(owner: object, token: Hashable, build: Callable[[], SegmentIndex]) -> SegmentIndex:
    """The segment index of ``owner`` (a map object), built by ``build()`` on first use.

    The entry is rebuilt when ``token`` (a cheap fingerprint of the owner's content, e.g. its line
    counts) changes. Objects that cannot be weakly referenced or hashed are not cached.
    """
    try:
        entry = _INDEXES.get(owner)
    except TypeError:  # not weak-referenceable, or unhashable (a dataclass with eq=True)
        return build()
    if entry is not None and entry[0] == token:
        return entry[1]
    index = build()
    _INDEXES[owner] = (token, index)
    return index
