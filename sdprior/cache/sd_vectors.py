"""SD vectors in a training cache: ``sd_vectors.parquet``, every sample's SD-map pieces with their OSM
attribute codes (:mod:`sdprior.vectors.sd`), from which :class:`~sdprior.cache.CacheDataset` makes the
sample's tokens (``read_sd_tokens``; ``ds[i]["sd_points"]``, ``["sd_attributes"]``, ``["sd_mask"]``).

Why pieces and not tokens: the online misalignment noise of training re-draws the raster at a perturbed
pose; moving tokens instead would carry lines past the patch edge and leave holes where lines come in.
So the cache keeps each sample's pieces in the ego frame of its recorded (noise-free) pose, clipped to
the patch grown by a margin (``margin_m``, at least what the build's own noise needs), and a read moves
them by the wanted pose offset (the build's noise by default, so that they match the cached raster), cuts
them to the patch and makes the tokens -- exactly the vectors of the perturbed pose while the offset
stays within the margin (:func:`sdprior.vectors.sd.perturb_vectors`). A sample's pieces are a few
kilobytes (see the README for the measured figure); making its tokens takes well under a millisecond.

Columns: ``sample`` (int64, the cache's sample index, sorted), ``points`` (list of float32: x0, y0, x1,
y1, ... ego metres, x forward, y left), and one int8 code column per attribute of
:data:`~sdprior.vectors.sd.SD_ATTRIBUTES`. The schema metadata ``sdprior_sd_vectors`` (JSON) holds
``format_version``, ``vocabulary_version``, ``attributes``, ``margin_m``, the token settings ``points``,
``max_length_m``, ``cap``, ``samples`` and ``samples_sha256`` (the manifest's: it ties the file to its
cache). pyarrow is imported inside the functions.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CacheError, ConfigError
from ..grid import EgoGrid, PoseNoise, non_negative_float, positive_float, positive_int
from ..vectors.sd import (
    DEFAULT_MAX_LENGTH_M,
    DEFAULT_TOKEN_CAP,
    DEFAULT_TOKEN_POINTS,
    SD_ATTRIBUTES,
    SD_VOCABULARY_VERSION,
    SDPatch,
    SDTokens,
    margin_needed,
    perturb_vectors,
    sd_tokens,
)
from .layout import SD_VECTORS_NAME
from .side_tables import SideTable

SD_VECTORS_FORMAT_VERSION = 1
SD_VECTORS_TABLE = SideTable(
    SD_VECTORS_NAME,
    b"sdprior_sd_vectors",
    SD_VECTORS_FORMAT_VERSION,
    "SD-vector",
    "vectors",
    "rebuild with 'sdprior cache ... --sd-vectors'",
)

#: default margin (metres) around the patch the pieces are kept for: room for online noise of a few metres
#: and degrees (a turn of 9 degrees, 3 sigma of 3-degree noise, moves a 120 x 60 m patch's corners by 10.5 m,
#: a 240 x 60 m one's by 19.4 m); bytes per sample grow little with it (see the README)
DEFAULT_MARGIN_M = 20.0


@dataclass(frozen=True)
class TokenSettings:
    """How a cache's tokens are made: ``points`` per token, ``max_length_m`` of road per token, ``cap``
    tokens per sample (:func:`sdprior.vectors.sd.sd_tokens`)."""

    points: int = DEFAULT_TOKEN_POINTS
    max_length_m: float = DEFAULT_MAX_LENGTH_M
    cap: int = DEFAULT_TOKEN_CAP

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", positive_int("sd_token_points", self.points))
        if self.points < 2:
            raise ConfigError(f"sd_token_points must be at least 2 (a token is a polyline); got {self.points}")
        object.__setattr__(self, "max_length_m", positive_float("sd_token_length", self.max_length_m))
        object.__setattr__(self, "cap", positive_int("sd_tokens_cap", self.cap))


@dataclass
class CacheSDVectors:
    """Every sample's pieces (ego frame of its recorded pose, clipped to the patch grown by ``margin_m``)
    and attribute codes, and the token settings."""

    patches: list[SDPatch]
    margin_m: float
    tokens: TokenSettings


def sd_vectors_of(
    poses: np.ndarray,
    cities: Sequence[str | None],
    stores: Mapping[str | None, str | Path],
    grid: EgoGrid,
    noise: PoseNoise,
    margin_m: float = DEFAULT_MARGIN_M,
    tokens: TokenSettings | None = None,
    progress: bool | None = None,
) -> CacheSDVectors:
    """The pieces of every sample (rows of ``poses``, city x, y metres, yaw degrees; ``cities`` routes
    each to its store among ``stores``, as the raster's), clipped to the patch of ``grid`` grown by
    ``margin_m`` or by what the build ``noise`` needs, whichever is larger. A store without the OSM
    attribute columns: one-line :class:`~sdprior.errors.InputFileError`. Writes nothing."""
    from tqdm import tqdm

    from ..raster.poses import FarPoseWarning
    from ..routing import rows_by_store
    from ..store import load_sdmap
    from ..vectors.sd import check_store_attributes, sd_patch_vectors

    margin = non_negative_float("sd_vectors_margin", margin_m)
    indices = np.arange(len(poses), dtype=np.int64)
    if not noise.is_zero:
        margin = max(margin, float(np.ceil(margin_needed(noise.offsets(indices), grid) * 10) / 10))
    groups = rows_by_store({k: Path(v) for k, v in stores.items()}, list(cities))
    maps = {path: load_sdmap(path) for path in groups}
    for sdmap in maps.values():
        check_store_attributes(sdmap)  # every store, before any work
    patches: list[SDPatch] = [SDPatch([], np.zeros((0, len(SD_ATTRIBUTES)), dtype=np.int64))] * len(poses)
    batch = 256
    bar = tqdm(total=len(poses), desc="SD vectors", unit=" samples", disable=None if progress is None else not progress)
    with bar, warnings.catch_warnings():
        warnings.simplefilter("ignore", FarPoseWarning)  # the build warns about far poses once
        for path, rows in groups.items():
            for start in range(0, len(rows), batch):
                part = rows[start : start + batch]
                found = sd_patch_vectors(maps[path], poses[part], grid, margin_m=margin)
                for row, patch in zip(part.tolist(), found):
                    patches[row] = patch
                bar.update(len(part))
    return CacheSDVectors(patches, margin, tokens or TokenSettings())


def write_sd_vectors(out: str | Path, vectors: CacheSDVectors, samples_sha256: str) -> Path:
    """Write ``<out>/sd_vectors.parquet`` atomically (replacing an older one) and return its path."""
    import pyarrow as pa

    counts = np.array([len(p.pieces) for p in vectors.patches], dtype=np.int64)
    pieces = [piece for patch in vectors.patches for piece in patch.pieces]
    flat = np.concatenate([p.reshape(-1) for p in pieces]).astype(np.float32) if pieces else np.zeros(0, np.float32)
    offsets = np.concatenate(([0], np.cumsum([2 * len(p) for p in pieces]))).astype(np.int32)
    codes = (
        np.concatenate([p.attributes for p in vectors.patches])
        if pieces
        else np.zeros((0, len(SD_ATTRIBUTES)), dtype=np.int64)
    )
    columns: dict[str, Any] = {
        "sample": pa.array(np.repeat(np.arange(len(counts), dtype=np.int64), counts)),
        "points": pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, pa.float32())),
    }
    for k, name in enumerate(SD_ATTRIBUTES):
        columns[name] = pa.array(codes[:, k].astype(np.int8))
    meta = {
        "vocabulary_version": SD_VOCABULARY_VERSION,
        "attributes": list(SD_ATTRIBUTES),
        "frame": "ego frame of each sample's recorded pose (x forward, y left, metres)",
        "margin_m": vectors.margin_m,
        "points": vectors.tokens.points,
        "max_length_m": vectors.tokens.max_length_m,
        "cap": vectors.tokens.cap,
        "samples": len(vectors.patches),
        "samples_sha256": samples_sha256,
    }
    return SD_VECTORS_TABLE.write(out, pa.table(columns), meta)


class SDVectorIndex:
    """A cache's ``sd_vectors.parquet`` read back: :meth:`patch` of sample i (O(1))."""

    def __init__(self, path: str | Path, n_samples: int | None = None, samples_sha256: str | None = None) -> None:
        self.path = Path(path)
        rebuild = SD_VECTORS_TABLE.rebuild
        with SD_VECTORS_TABLE.reading(self.path):
            table, meta = SD_VECTORS_TABLE.load(self.path)
            sample = table.column("sample").to_numpy()
            points = table.column("points").combine_chunks()
            self._flat = points.values.to_numpy().astype(np.float64).reshape(-1, 2)
            self._bounds = points.offsets.to_numpy() // 2
            codes = [table.column(name).to_numpy().astype(np.int64) for name in meta["attributes"]]
        SD_VECTORS_TABLE.check_version(self.path, meta)
        if tuple(meta["attributes"]) != SD_ATTRIBUTES or meta.get("vocabulary_version") != SD_VOCABULARY_VERSION:
            raise CacheError(
                f"{self.path} holds attribute codes of vocabulary {meta.get('vocabulary_version')}, this sdprior "
                f"reads {SD_VOCABULARY_VERSION}; {rebuild}"
            )
        self.meta = meta
        self.margin_m = float(meta["margin_m"])
        self.tokens = TokenSettings(int(meta["points"]), float(meta["max_length_m"]), int(meta["cap"]))
        self.codes = np.stack(codes, axis=1) if codes else np.zeros((0, len(SD_ATTRIBUTES)), dtype=np.int64)
        self.starts = SD_VECTORS_TABLE.sample_starts(self.path, meta, sample, n_samples, samples_sha256)

    def __len__(self) -> int:
        return len(self.starts) - 1

    def patch(self, i: int) -> SDPatch:
        """Sample ``i``'s stored pieces (ego frame of its recorded pose, within the margin) and codes."""
        lo, hi = int(self.starts[i]), int(self.starts[i + 1])
        bounds = self._bounds[lo : hi + 1]
        pieces = [self._flat[a:b] for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist())]
        return SDPatch(pieces, self.codes[lo:hi])

    def vectors(self, i: int, offset: Any, grid: EgoGrid) -> SDPatch:
        """Sample ``i``'s pieces seen from its recorded pose moved by ``offset`` (dx, dy m, dyaw deg),
        cut to the patch (a :class:`~sdprior.vectors.sd.MarginWarning` beyond the margin)."""
        pieces, codes = self.patch(i)
        return perturb_vectors(pieces, codes, offset, grid, self.margin_m)

    def tokens_of(self, patch: SDPatch, settings: TokenSettings | None = None) -> SDTokens:
        """The tokens of ``patch`` with the cache's token settings (or ``settings``)."""
        s = settings or self.tokens
        return sd_tokens(patch.pieces, patch.attributes, s.points, s.max_length_m, s.cap)


def sd_vectors_problem(root: Path, n_samples: int, samples_sha256: str | None = None) -> str | None:
    """Why a cache's ``sd_vectors.parquet`` is unreadable or of other samples, or ``None`` (also ``None``
    for a cache without SD vectors)."""
    return SD_VECTORS_TABLE.problem(root, lambda path: SDVectorIndex(path, n_samples, samples_sha256))


def describe(vectors: CacheSDVectors) -> str:
    """'N pieces of M samples (margin m)' for messages."""
    pieces = sum(len(p.pieces) for p in vectors.patches)
    return f"{pieces} SD pieces of {len(vectors.patches)} samples (margin {vectors.margin_m:g} m)"
