"""The attribute vocabulary of SD vectors (torch-free): one integer code per OSM attribute value.

**The vocabulary** (:data:`SD_VOCABULARY`, version :data:`SD_VOCABULARY_VERSION`): per attribute, the
label of each code; code 0 is ``"unknown"`` everywhere (OSM has no value, or one outside the list).
Codes are stable: a new value is appended at the end of its list and the version goes up; no code
ever changes meaning. ``oneway`` is normalised to the piece's drawing direction: ``forward`` (traffic
runs in the order of the piece's points: OSM ``yes``/``true``/``1``), ``backward`` (against it: ``-1``,
``reverse``), ``both`` (``no``/``false``/``0``); time-dependent values (``reversible``, ``alternating``)
are unknown. A piece drawn reversed (:func:`reverse_pieces`) swaps forward and backward. ``lanes`` is
clipped to 1..8 (code k = k lanes, 8 = eight or more), ``layer`` to -5..5 (code = layer + 6), ``bridge``
and ``tunnel`` are ``yes`` (any OSM value but ``no``: viaduct, culvert, building_passage...) or ``no``;
as everywhere, untagged is unknown (in OSM practice an untagged way is no bridge).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from ..errors import ConfigError, InputFileError

#: version of :data:`SD_VOCABULARY` (raised whenever a value is appended; codes never change meaning)
SD_VOCABULARY_VERSION = 1

#: the attributes of every SD piece, in column order of the (P, A) attribute arrays
SD_ATTRIBUTES: tuple[str, ...] = ("category", "highway", "oneway", "lanes", "layer", "bridge", "tunnel")

#: the code of "no value" in every attribute
UNKNOWN = 0

#: highway values with a code of their own, in code order from 2 (1 is any other value). Written out
#: here rather than derived from sdprior.osm.categories so that the codes cannot move when a preset does.
_HIGHWAYS = (
    "motorway",
    "trunk",
    "primary",
    "secondary",
    "tertiary",
    "unclassified",
    "residential",
    "motorway_link",
    "trunk_link",
    "primary_link",
    "secondary_link",
    "tertiary_link",
    "living_street",
    "pedestrian",
    "track",
    "bus_guideway",
    "escape",
    "raceway",
    "road",
    "busway",
    "service",
)

#: per attribute, the label of each code (index = code); code 0 is "unknown" in every attribute
SD_VOCABULARY: dict[str, tuple[str, ...]] = {
    "category": ("unknown", "road", "link", "special", "service"),
    "highway": ("unknown", "other", *_HIGHWAYS),
    "oneway": ("unknown", "forward", "backward", "both"),
    "lanes": ("unknown", *(str(k) for k in range(1, 9))),
    "layer": ("unknown", *(str(k) for k in range(-5, 6))),
    "bridge": ("unknown", "yes", "no"),
    "tunnel": ("unknown", "yes", "no"),
}

#: codes per attribute (what an embedding table of each attribute needs)
SD_VOCABULARY_SIZES: dict[str, int] = {name: len(labels) for name, labels in SD_VOCABULARY.items()}

FORWARD, BACKWARD, BOTH = 1, 2, 3
_ONEWAY_RAW = {"yes": FORWARD, "true": FORWARD, "1": FORWARD, "-1": BACKWARD, "reverse": BACKWARD}
_ONEWAY_RAW |= {"no": BOTH, "false": BOTH, "0": BOTH}
MAX_LANES = 8
LAYER_RANGE = (-5, 5)

#: attribute columns an SD-map store must have for vectors (``category`` and ``highway`` every store has)
STORE_ATTRIBUTE_COLUMNS: tuple[str, ...] = ("oneway", "lanes", "layer", "bridge", "tunnel")


def _check_name(name: str) -> None:
    if name not in SD_VOCABULARY:
        raise ConfigError(f"unknown SD attribute {name!r}; the attributes are {', '.join(SD_ATTRIBUTES)}")


def _is_null(value: object) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _int_or_none(value: object) -> int | None:
    if _is_null(value):
        return None
    try:
        return int(float(str(value).split(";")[0].strip()))
    except (TypeError, ValueError):
        return None


def encode_attribute(name: str, values: Sequence[object] | np.ndarray) -> np.ndarray:
    """Codes (int64) of raw store values of attribute ``name`` (one per way; ``None``/NaN: unknown).

    ``category`` and ``highway`` take their names (a highway value not listed is ``other``), ``oneway``
    OSM's values relative to the way's own direction, ``lanes`` / ``layer`` numbers (or numeric text),
    ``bridge`` / ``tunnel`` OSM's values. See the module docstring for the rules.
    """
    _check_name(name)
    out = np.zeros(len(values), dtype=np.int64)
    labels = SD_VOCABULARY[name]
    for i, value in enumerate(values.tolist() if isinstance(values, np.ndarray) else values):
        if _is_null(value):
            continue
        if name in ("category", "highway"):
            text = str(value).strip()
            out[i] = labels.index(text) if text in labels[1:] else (1 if name == "highway" and text else 0)
        elif name == "oneway":
            out[i] = _ONEWAY_RAW.get(str(value).strip().lower(), UNKNOWN)
        elif name == "lanes":
            number = _int_or_none(value)
            out[i] = UNKNOWN if number is None or number < 1 else min(number, MAX_LANES)
        elif name == "layer":
            number = _int_or_none(value)
            if number is not None:
                out[i] = int(np.clip(number, *LAYER_RANGE)) - LAYER_RANGE[0] + 1
        else:  # bridge, tunnel
            text = str(value).strip().lower()
            out[i] = 2 if text == "no" else (1 if text else UNKNOWN)
    return out


def decode_attribute(name: str, codes: npt.ArrayLike) -> np.ndarray:
    """Labels (object array of str; ``None`` for unknown) of the codes of attribute ``name``."""
    _check_name(name)
    labels = SD_VOCABULARY[name]
    codes = np.asarray(codes, dtype=np.int64)
    if codes.size and (codes.min() < 0 or codes.max() >= len(labels)):
        raise ConfigError(f"{name} codes must lie in 0..{len(labels) - 1}; got {codes.min()}..{codes.max()}")
    table = np.array([None, *labels[1:]], dtype=object)
    return table[codes]


def label_codes(name: str, labels: Sequence[str | None] | np.ndarray) -> np.ndarray:
    """Codes of labels of attribute ``name`` (the inverse of :func:`decode_attribute`; ``None``: unknown)."""
    _check_name(name)
    vocabulary = SD_VOCABULARY[name]
    out = np.zeros(len(labels), dtype=np.int64)
    for i, label in enumerate(labels):
        if _is_null(label) or label == "unknown":
            continue
        if label not in vocabulary:
            raise ConfigError(f"{name}: unknown label {label!r}; the labels are {', '.join(vocabulary)}")
        out[i] = vocabulary.index(str(label))
    return out


def reverse_oneway(codes: npt.ArrayLike) -> np.ndarray:
    """``oneway`` codes of pieces drawn the other way round: forward and backward swap."""
    codes = np.array(codes, dtype=np.int64, copy=True)
    forward, backward = codes == FORWARD, codes == BACKWARD
    codes[forward], codes[backward] = BACKWARD, FORWARD
    return codes


def check_store_attributes(sdmap: object) -> None:
    """:class:`~sdprior.errors.InputFileError` (one line) when ``sdmap`` lacks the OSM attribute columns
    vectors carry (:data:`STORE_ATTRIBUTE_COLUMNS`): a store written by another tool or from bare lines."""
    table = getattr(sdmap, "attributes", None)
    names = list(getattr(table, "column_names", ()))
    missing = [c for c in STORE_ATTRIBUTE_COLUMNS if c not in names]
    if missing:
        where = getattr(sdmap, "path", None)
        what = f"SD-map store {where}" if where else "the SD map"
        raise InputFileError(
            f"{what} has no {', '.join(missing)} column(s): SD vectors carry OSM attributes; "
            "extract the store with 'sdprior extract --city NAME --osm FILE'"
        )


def attribute_codes(sdmap: Any) -> np.ndarray:
    """(ways, A) int64 codes of every way of ``sdmap`` (an :class:`~sdprior.store.SDMap`), columns
    :data:`SD_ATTRIBUTES`; ``oneway`` relative to the way's own point order. Cached with the map object."""
    check_store_attributes(sdmap)
    cached = _CODES.get(id(sdmap))
    if cached is not None and cached[0] is sdmap:
        return cached[1]
    codes = np.stack([encode_attribute(name, sdmap.column(name)) for name in SD_ATTRIBUTES], axis=1)
    codes = codes.reshape(len(sdmap), len(SD_ATTRIBUTES))
    _CODES.clear()  # one map at a time: maps are large, and a process rarely alternates between them
    _CODES[id(sdmap)] = (sdmap, codes)
    return codes


_CODES: dict[int, tuple[object, np.ndarray]] = {}
