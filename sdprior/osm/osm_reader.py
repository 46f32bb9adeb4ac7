"""Read highway ways from OSM files (.osm.pbf, .osm, .osm.bz2, .osm.gz) with pyosmium.

Streaming: pyosmium reads the file block by block, resolves node locations through an index, and a
C++-side tag filter hands only the selected highway ways to Python. Geometries come out as WKB and are
decoded by shapely in one vectorised call.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np
import shapely

from ..errors import FrameError, InputFileError, first_line

if TYPE_CHECKING:
    import osmium

OSM_SUFFIXES = (".osm.pbf", ".pbf", ".osm", ".osm.bz2", ".osm.gz", ".osm.xml")

#: tags copied from each way (others are dropped)
WAY_TAGS = ("highway", "name", "oneway", "lanes", "layer", "bridge", "tunnel", "area")

#: files up to this size use libosmium's in-memory ``flex_mem`` node index; larger ones a disk-backed
#: ``dense_file_array`` in a temporary file, so country or planet extracts do not need all RAM.
IN_MEMORY_INDEX_MAX_BYTES = 1 << 30

#: libosmium's fixed-point value of an undefined location (no node found in the index)
_UNDEFINED_COORDINATE = 2**31 - 1


@dataclass
class RawWays:
    """Ways read from a source: WGS84 geometries (lon/lat degrees) and their tag columns."""

    osm_id: list[int | None] = field(default_factory=list)
    tags: dict[str, list[str | None]] = field(default_factory=lambda: {k: [] for k in WAY_TAGS})
    geometry: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=object))
    skipped_missing_nodes: int = 0
    has_tags: bool = True

    def __len__(self) -> int:
        return len(self.geometry)


def is_osm_file(path: Path) -> bool:
    """True for the OSM formats pyosmium reads."""
    name = path.name.lower()
    return any(name.endswith(s) for s in OSM_SUFFIXES)


#: what :func:`sniff_osm_content` can recognise: the name of the format and the extension that reads it
OSM_CONTENT = {
    "pbf": ("an OSM PBF file (it starts with an OSMHeader block)", ".osm.pbf"),
    "xml": ("an OSM XML file (its root element is <osm>)", ".osm"),
    "gz": ("a gzip-compressed OSM XML file", ".osm.gz"),
    "bz2": ("a bzip2-compressed OSM XML file", ".osm.bz2"),
}

_SNIFF_BYTES = 4096


def sniff_osm_content(path: Path) -> str | None:
    """Which OSM format ``path`` holds by its first bytes, whatever its name: a key of :data:`OSM_CONTENT`,
    or ``None`` (not OSM, or unreadable: the reader for its extension reports that).

    PBF: a 4-byte big-endian BlobHeader length, then the BlobHeader, whose ``type`` is ``OSMHeader`` in the
    first block of every PBF file. XML: an ``<osm`` root element (after an optional XML declaration and
    comments); gzip and bzip2 files are recognised when their first decompressed bytes are OSM XML.
    """
    import bz2
    import gzip

    try:
        with open(path, "rb") as fh:
            head = fh.read(_SNIFF_BYTES)
        if len(head) >= 8:
            header_length = int.from_bytes(head[:4], "big")
            if 0 < header_length <= 64 * 1024 and b"OSMHeader" in head[4 : 4 + header_length]:
                return "pbf"
        if _is_osm_xml(head):
            return "xml"
        for key, magic, opener in (("gz", b"\x1f\x8b", gzip.open), ("bz2", b"BZh", bz2.open)):
            if head.startswith(magic):
                with opener(path, "rb") as fh:
                    return key if _is_osm_xml(fh.read(_SNIFF_BYTES)) else None
    except (OSError, EOFError, ValueError):
        return None
    return None


def _is_osm_xml(head: bytes) -> bool:
    text = head.removeprefix(b"\xef\xbb\xbf").lstrip()
    return text.startswith(b"<") and re.search(rb"<osm[\s>/]", text) is not None


def _index_spec(path: Path) -> tuple[str, Path | None]:
    if path.stat().st_size <= IN_MEMORY_INDEX_MAX_BYTES:
        return "flex_mem", None
    fd, name = tempfile.mkstemp(prefix="sdprior-nodes-", suffix=".idx")
    os.close(fd)
    return f"dense_file_array,{name}", Path(name)


def read_osm_ways(path: str | Path, highways: Iterable[str] | None) -> RawWays:
    """Highway ways of an OSM file with node locations, as WGS84 LineStrings.

    ``highways``: highway values to keep (``None``: every way with a ``highway`` tag). Ways whose
    nodes are missing from the file are skipped and counted; nodes with out-of-range coordinates raise
    :class:`FrameError`; unreadable files raise :class:`InputFileError`.
    """
    import osmium
    from tqdm import tqdm

    path = Path(path)
    index_spec, index_file = _index_spec(path)
    tag_filter: osmium.filter.KeyFilter | osmium.filter.TagFilter
    if highways is None:
        tag_filter = osmium.filter.KeyFilter("highway")
    else:
        tag_filter = osmium.filter.TagFilter(*[("highway", h) for h in sorted(set(highways))])
    factory = osmium.geom.WKBFactory()
    out = RawWays()
    wkbs: list[bytes] = []
    show_progress = sys.stderr.isatty() and path.stat().st_size > 50 * (1 << 20)
    try:
        processor = (
            osmium.FileProcessor(str(path), osmium.osm.NODE | osmium.osm.WAY)
            .with_locations(index_spec)
            .with_filter(osmium.filter.EntityFilter(osmium.osm.WAY))
            .with_filter(tag_filter)
        )
        with tqdm(desc=f"reading {path.name}", unit=" ways", disable=not show_progress) as bar:
            for way in cast("Iterator[osmium.osm.Way]", iter(processor)):  # the entity filter passes ways only
                bar.update()
                try:
                    # WKBFactory returns hex text; shapely decodes raw bytes about 4x faster than hex
                    wkbs.append(bytes.fromhex(factory.create_linestring(way)))
                except osmium.InvalidLocationError:
                    _raise_if_out_of_range(way, path)
                    out.skipped_missing_nodes += 1
                    continue
                except RuntimeError:  # fewer than two distinct locations: not a line
                    out.skipped_missing_nodes += 1
                    continue
                tags = way.tags
                out.osm_id.append(way.id)
                for key in WAY_TAGS:
                    out.tags[key].append(tags.get(key))
    except RuntimeError as exc:
        raise InputFileError(f"cannot read {path.name}: {first_line(exc)} (truncated or not an OSM file?)") from None
    finally:
        if index_file is not None:
            index_file.unlink(missing_ok=True)
    out.geometry = shapely.from_wkb(wkbs, on_invalid="ignore") if wkbs else np.empty(0, dtype=object)
    return out


def _raise_if_out_of_range(way: osmium.osm.Way, path: Path) -> None:
    for node in way.nodes:
        loc = node.location
        undefined = loc.x == _UNDEFINED_COORDINATE and loc.y == _UNDEFINED_COORDINATE
        if not undefined and not loc.valid():
            raise FrameError(
                f"{path.name}: way {way.id} has node {node.ref} with coordinates out of range "
                f"(longitude must be in [-180, 180], latitude in [-90, 90])"
            )
