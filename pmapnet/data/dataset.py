"""Torch data over sdprior training caches: float tensors, online SD misalignment, cached BEV features.

:class:`MapDataset` wraps :class:`sdprior.cache.CacheDataset`; ``ds[i]`` (or ``ds[(epoch, i)]``, see
below) is a dict of tensors, the model's batch keys (``pmapnet.models.PMapNet.forward``):

- ``"sd"``: (C_sd, H, W) float32, the SD prior (0/1 planes; metres in the ``distance`` mode);
- ``"gt"``: (3, H, W) float32 0/1 HD ground truth (divider, ped_crossing, boundary);
- ``"instances"``: (3, H, W) int64 instance ids, when the cache has them (``sdprior cache --instances``);
- ``"directions"``: (37, H, W) float32 0/1 direction targets, when cached (``--directions``);
- ``"index"``: () int64, the sample's index in the cache (seeds per-sample simulation noise);
- ``"bev"``: (C, H, W) float32 cached BEV features (only with ``bev_dir``: for a BEV source that
  requires ``"bev"``, the built-in ``cached``);
- ``"points"``: (N, 5) float32 LiDAR points x, y, z, intensity, dt in the sample's ego frame (only with
  ``points=True``: for a BEV source that requires ``"points"``, the built-in ``lidar``; the cache must be
  built with ``sdprior cache ... --lidar``): those on the grid, at most ``max_points`` of them (a seeded
  uniform subsample, :mod:`pmapnet.data.points`). Batch them with :func:`pmapnet.data.collate_batch`,
  which pads them and adds ``"points_mask"``;
- ``"images"`` (N, 3, h, w) uint8 RGB, ``"intrinsics"`` (N, 3, 3), ``"cam_to_ego"`` (N, 4, 4) float32: the
  sample's camera images, decoded in the loader's workers and resized to ``image_size`` with their
  intrinsics adjusted, in the order ``cameras`` (only with ``cameras``: for a BEV source that requires
  ``"images"``, the built-in ``camera``; the cache must be built with ``sdprior cache ... --cameras``;
  :mod:`pmapnet.data.cameras`);
- ``"sd_points"`` (P, K, 2) float32 ego metres, ``"sd_attributes"`` (P, A) int64, ``"sd_mask"`` (P,) bool:
  the SD polyline tokens (only with ``tokens=True``: for ``model.sd_input`` tokens / both; the cache must
  be built with ``sdprior cache ... --sd-vectors``), under the same SD input mode as the raster
  (:mod:`pmapnet.data.tokens`: ``none`` masks them all, ``noise``/``shifted`` cut them at the pose the
  raster is re-drawn at). :func:`pmapnet.data.collate_batch` pads them per batch.

**SD input** (:class:`SDInput`): ``cached`` uses the cache's rasters as they are; ``none`` zeroes them
(the prior-reliance diagnostic of ``pmapnet eval --sd none``); ``noise`` re-draws every sample's raster
from the cache's SD-map store (``CacheDataset.store_paths``, loaded once per process) with the cache's
raster spec at the sample's pose perturbed by :class:`sdprior.PoseNoise` ``(xy_m, yaw_deg, seed +
epoch)`` — online misalignment augmentation, fresh noise every epoch (a sample's noise depends only on
the seed, the epoch and its index, never on batches, workers or processes); ``shifted`` re-draws it at
the pose displaced by a fixed ego-frame offset (``dx`` forward, ``dy`` left metres, ``dyaw`` degrees
counter-clockwise) — a localisation error of that size (``pmapnet eval --sd shifted``). The cache's
own build-time noise is not re-applied by ``noise``/``shifted``: they draw from the recorded poses.

The epoch reaches the dataset through the index: the training sampler yields ``(epoch, i)`` keys, so
online noise is fresh every epoch even with persistent DataLoader workers; a plain ``ds[i]`` is epoch 0.

**Cached BEV features** (the ``cached`` BEV source) — file layout: one ``.npy`` file per sample,
``<bev_dir>/<sample_id>.npy``, holding a (C, H, W) float16 or float32 array on the cache's ego grid
(H lateral rows, W forward columns, the sdprior raster layout), where ``sample_id`` is the cache's
``index.parquet`` sample id (a sample id with ``/`` is a sub-directory path). ``bev_dir`` defaults to
``<cache>/bev``. Every sample's file must exist (checked when the dataset is opened, naming the first
missing one); shapes are checked on load.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from sdprior.cache import CacheDataset
from sdprior.errors import SdpriorError, first_line
from sdprior.grid import EgoGrid, PoseNoise

from ..errors import DataError
from .cameras import camera_tensors
from .points import cap_points, check_points, crop_to_grid
from .tokens import check_tokens, token_item

#: modes of :class:`SDInput`
SD_MODES = ("cached", "none", "noise", "shifted")

#: the cache arrays the model reads, and the dtype each becomes
_ARRAY_DTYPES = {"sd": np.float32, "gt": np.float32, "instances": np.int64, "directions": np.float32}


@dataclass(frozen=True)
class SDInput:
    """How the SD prior enters the model (see the module docstring): ``mode`` in :data:`SD_MODES`;
    ``xy_m``/``yaw_deg``: noise standard deviations (``noise``); ``seed``: noise seed base (epoch e
    uses ``seed + e``); ``shift``: (dx forward m, dy left m, dyaw degrees) (mode ``shifted``)."""

    mode: str = "cached"
    xy_m: float = 0.0
    yaw_deg: float = 0.0
    seed: int = 0
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.mode not in SD_MODES:
            raise DataError(f"unknown SD input mode {self.mode!r}; use one of {', '.join(SD_MODES)}")
        if len(self.shift) != 3 or not all(math.isfinite(float(v)) for v in self.shift):
            raise DataError(f"SD shift must be three finite numbers (dx m, dy m, dyaw deg); got {self.shift!r}")

    @property
    def redraws(self) -> bool:
        """True when rasters are drawn from the SD-map store (``noise`` with non-zero noise, ``shifted``)."""
        if self.mode == "noise":
            return self.xy_m > 0 or self.yaw_deg > 0
        return self.mode == "shifted"


# -- cache facts ----------------------------------------------------------------------------------------


def cache_channels(cache: CacheDataset, name: str = "sd") -> int:
    """C of a cached array as ``ds[i]`` returns it (``sd``: C_sd)."""
    return int(cache.array_info(name).shape[0])


def open_cache(path: str | Path, role: str, require_gt: bool = True, why: str = "") -> CacheDataset:
    """A cache opened for ``role`` ("training", "validation", "evaluation"); refuses one without ``gt``
    (``why``: the reason given, e.g. "the observed BEV source simulates perception from it")."""
    why = f"; {why}" if why else ""
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"{role} cache not found: {path} (build one with 'sdprior cache ... --hdmap SRC')")
    cache = CacheDataset(path, copy=False)
    if cache.has_points or cache.has_cameras or cache.has_sd_vectors:  # read by MapDataset, only when needed
        cache = CacheDataset(path, arrays=list(cache.available), copy=False)
    if require_gt and not cache.has("gt"):
        raise DataError(
            f"{role} cache {path} has no ground truth ('gt'{why}); rebuild it with 'sdprior cache ... --hdmap SRC'"
        )
    if len(cache) == 0:
        raise DataError(f"{role} cache {path} holds no samples")
    return cache


def check_compatible(a: CacheDataset, b: CacheDataset, what: str = "training and validation caches") -> None:
    """Two caches a model can move between: the same ego grid and the same SD channels."""
    check_same_grid(a, b, what)
    ca, cb = cache_channels(a, "sd"), cache_channels(b, "sd")
    if ca != cb:
        raise DataError(
            f"the {what} differ in SD channels: {ca} ({a.path}) vs {cb} ({b.path}); build both with the same --channels"
        )


def grid_text(grid: EgoGrid) -> str:
    """``"120x60 m @ 0.3 m"``: a grid in messages."""
    return f"{grid.range_x:g}x{grid.range_y:g} m @ {grid.resolution:g} m"


def check_same_grid(a: CacheDataset, b: CacheDataset, what: str = "training and validation caches") -> None:
    """Two caches on the same ego grid (a DataError naming both otherwise)."""
    if a.grid != b.grid:
        raise DataError(
            f"the {what} differ in grid: {grid_text(a.grid)} ({a.path}) vs {grid_text(b.grid)} ({b.path}); "
            "build both with the same --range and --res"
        )


def default_bev_dir(cache: CacheDataset) -> Path:
    """Where cached BEV features of ``cache`` are looked for when no directory is given: ``<cache>/bev``."""
    return cache.path / "bev"


# -- the dataset ----------------------------------------------------------------------------------------

_STORES: dict[str, Any] = {}


def _store(path: Path, sha256: str | None) -> Any:
    """An SD-map store, loaded once per process (DataLoader workers each load their own)."""
    key = str(path)
    sdmap = _STORES.get(key)
    if sdmap is None:
        from sdprior.store import load_sdmap

        if not path.is_file():
            raise DataError(
                f"SD-map store {path} (recorded in the cache) not found; online SD rasters need the store "
                "the cache was built from"
            )
        sdmap = load_sdmap(path)
        found = getattr(sdmap, "sha256", None)
        if sha256 and found and found != sha256:
            raise DataError(
                f"SD-map store {path} changed since the cache was built (sha256 differs); rebuild the cache"
            )
        _STORES[key] = sdmap
    return sdmap


class MapDataset(Dataset):
    """Map-style torch dataset over an sdprior cache (see the module docstring for the items).

    ``cache``: a cache directory or an open :class:`~sdprior.cache.CacheDataset`. ``sd``: the SD input
    (``None``: items carry no ``"sd"`` and the cache need not hold one: GT-only use, MAE pre-training).
    ``bev_dir``: cached BEV features to return as ``"bev"`` (``None``: none; :func:`default_bev_dir` is
    where they usually are); ``bev_channels``: their expected C (checked). ``require_gt``: refuse a cache
    without ground truth. ``points``: return the sample's LiDAR points (the cache must have them), cropped
    to the grid and capped at ``max_points`` (0: no cap) by a subsample seeded with ``points_seed``, the
    epoch and the sample index. ``cameras``: return the images of these cameras (in this order; the cache
    must have them), resized to ``image_size`` = (height, width) pixels (None: no images).
    """

    def __init__(
        self,
        cache: str | Path | CacheDataset,
        sd: SDInput | None = SDInput(),
        bev_dir: str | Path | None = None,
        bev_channels: int | None = None,
        require_gt: bool = True,
        role: str = "training",
        points: bool = False,
        max_points: int = 0,
        points_seed: int = 0,
        cameras: Sequence[str] | None = None,
        image_size: tuple[int, int] = (128, 352),
        tokens: bool = False,
        token_vocab: Sequence[int] = (),
    ) -> None:
        self.cache = cache if isinstance(cache, CacheDataset) else open_cache(cache, role, require_gt)
        self.grid = self.cache.grid
        self.spec = self.cache.spec
        self.sd = sd
        self.sd_channels = cache_channels(self.cache, "sd") if sd is not None else 0
        self.arrays = [a for a in _ARRAY_DTYPES if self.cache.has(a)]
        self._stores: dict[str, tuple[Path, str | None]] = {}
        if sd is not None and sd.redraws:
            sha = {city: info.get("sha256") for city, info in self.cache.manifest.get("stores", {}).items()}
            self._stores = {city: (path, sha.get(city)) for city, path in self.cache.store_paths.items()}
            if not self._stores:
                raise DataError(f"cache {self.cache.path} records no SD-map store; online SD rasters need one")
            for path, digest in self._stores.values():
                _store(path, digest)  # fail now, not in a worker
        self.bev_dir: Path | None = None
        self.bev_channels = bev_channels
        if bev_dir is not None:
            self.bev_dir = Path(bev_dir)
            self._check_bev()
        self.points = bool(points)
        self.max_points, self.points_seed = int(max_points), int(points_seed)
        if self.points and not getattr(self.cache, "has_points", False):
            raise DataError(
                f"{role} cache {self.cache.path} has no LiDAR points; the BEV source reads them: rebuild it "
                "with 'sdprior cache ... --lidar'"
            )
        self.cameras = tuple(cameras) if cameras is not None else None
        self.image_size = (int(image_size[0]), int(image_size[1]))
        if self.cameras is not None and not getattr(self.cache, "has_cameras", False):
            raise DataError(
                f"{role} cache {self.cache.path} has no camera images; the BEV source reads them: rebuild it "
                "with 'sdprior cache ... --cameras'"
            )
        if self.cameras is not None:
            recorded = tuple(self.cache.camera_names)
            missing = [c for c in self.cameras if c not in recorded]
            if missing:
                raise DataError(
                    f"{role} cache {self.cache.path} has no camera {missing[0]} (model.camera.cameras); it records "
                    f"{', '.join(recorded) or 'none'}: set model.camera.cameras or rebuild with --cameras"
                )
        self.tokens = bool(tokens)
        self.token_vocab = tuple(int(v) for v in token_vocab)
        if self.tokens and not getattr(self.cache, "has_sd_vectors", False):
            raise DataError(
                f"{role} cache {self.cache.path} has no SD vectors; model.sd_input tokens/both reads them: rebuild "
                "it with 'sdprior cache ... --sd-vectors'"
            )
        if self.tokens and sd is None:
            raise DataError("SD tokens need an SD input mode (sd=SDInput(...))")

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"sample index must be an integer; got {index!r}")
        raw = self.cache[int(index)]
        i = int(raw["index"])
        item: dict[str, torch.Tensor] = {}
        for name in self.arrays:
            if name == "sd":
                continue
            item[name] = torch.from_numpy(np.array(raw[name], dtype=_ARRAY_DTYPES[name]))
        if self.sd is not None:
            item["sd"] = self._sd(raw, i, int(epoch))
        item["index"] = torch.tensor(i, dtype=torch.int64)
        if self.bev_dir is not None:
            item["bev"] = self._bev(raw["sample_id"])
        if self.points:
            item["points"] = torch.from_numpy(self.read_points(int(index), int(epoch)))
        if self.cameras is not None:
            item.update(self.read_cameras(int(index)))
        if self.tokens:
            item.update(self.read_tokens(int(index), i, int(epoch)))
        return item

    # -- SD polyline tokens -----------------------------------------------------------------------------
    def read_tokens(self, index: int, sample: int | None = None, epoch: int = 0) -> dict[str, torch.Tensor]:
        """Sample ``index``'s SD tokens under the dataset's SD input mode at ``epoch``, as
        ``ds[(epoch, index)]`` gives them (:mod:`pmapnet.data.tokens`); ``sample``: its global index (seeds
        the noise; default: read). ``cached`` reads them at the pose the cached raster was drawn at;
        ``noise``/``shifted`` at the recorded pose moved by the offset the raster is re-drawn with
        (``CacheDataset.read_sd_tokens(i, offset)``: the pieces re-cut to the moved patch)."""
        sd = self.sd if self.sd is not None else SDInput()
        offset: tuple[float, float, float] | None = None
        if sd.mode == "shifted":
            offset = (float(sd.shift[0]), float(sd.shift[1]), float(sd.shift[2]))
        elif sd.redraws:  # online noise
            if sample is None:
                sample = int(self.cache[int(index)]["index"])
            dx, dy, dyaw = PoseNoise(sd.xy_m, sd.yaw_deg, sd.seed + epoch).offsets([sample])[0]
            offset = (float(dx), float(dy), float(dyaw))
        elif sd.mode == "noise":  # no noise drawn: the raster is the cached one, so are the tokens
            offset = None
        what = f"cache {self.cache.path} sample {index}"
        try:
            raw = self.cache.read_sd_tokens(int(index), offset)  # a MarginWarning when beyond the cached margin
        except (OSError, ValueError, KeyError, SdpriorError) as exc:
            raise DataError(f"{what}: cannot read the SD tokens ({first_line(exc)})") from None
        arrays = check_tokens(
            {"sd_points": raw.points, "sd_attributes": raw.attributes, "sd_mask": raw.mask}, what, self.token_vocab
        )
        return token_item(arrays, sd.mode)

    # -- cameras ----------------------------------------------------------------------------------------
    def read_cameras(self, index: int) -> dict[str, torch.Tensor]:
        """Sample ``index``'s ``images``, ``intrinsics`` and ``cam_to_ego`` as ``ds[index]`` gives them
        (decoded, ordered as ``cameras``, resized to ``image_size``)."""
        cameras = self.cameras if self.cameras is not None else ()
        try:
            # resized while decoding (a reduced JPEG decode where the image is large enough: ~5x faster)
            raw = self.cache.read_cameras(int(index), size=(self.image_size[1], self.image_size[0]))
        except (OSError, ValueError, SdpriorError) as exc:
            raise DataError(
                f"cache {self.cache.path}: cannot read the camera images of sample {index} ({first_line(exc)})"
            ) from None
        return camera_tensors(
            raw["names"],
            raw["images"],
            raw["intrinsics"],
            raw["sample_ego_from_camera"],
            cameras,
            self.image_size,
            what=f"cache {self.cache.path} sample {index}",
        )

    # -- LiDAR points -----------------------------------------------------------------------------------
    def read_points(self, index: int, epoch: int = 0) -> np.ndarray:
        """The points (N, 5) float32 of sample ``index`` at ``epoch`` as ``ds[(epoch, index)]["points"]``
        gives them: on the grid, capped at ``max_points`` (see the class docstring)."""
        try:
            raw = self.cache.read_points(int(index))
        except (OSError, ValueError) as exc:
            raise DataError(
                f"cache {self.cache.path}: cannot read the points of sample {index} ({first_line(exc)})"
            ) from None
        points = crop_to_grid(check_points(raw, f"cache {self.cache.path} sample {index}"), self.grid)
        return cap_points(points, self.max_points, self.points_seed, epoch, index)

    # -- SD input ---------------------------------------------------------------------------------------
    def sd_raster(self, index: int, epoch: int = 0) -> torch.Tensor:
        """The SD input (C_sd, H, W) float32 of sample ``index`` at ``epoch``, as ``ds[(epoch, index)]`` gives it."""
        raw = self.cache[int(index)]
        return self._sd(raw, int(raw["index"]), int(epoch))

    def _sd(self, raw: dict[str, Any], index: int, epoch: int) -> torch.Tensor:
        sd = self.sd
        if sd is None:  # pragma: no cover - __getitem__ only calls this with an SD input
            raise DataError("this dataset was opened without an SD input")
        if sd.mode == "none":
            return torch.zeros((self.sd_channels, *self.grid.shape), dtype=torch.float32)
        if not sd.redraws:
            return torch.from_numpy(np.array(raw["sd"], dtype=np.float32))
        pose = np.asarray(raw["pose"], dtype=np.float64).reshape(1, 3)
        if sd.mode == "shifted":
            pose = shift_poses(pose, sd.shift)
            noise = PoseNoise()
        else:
            noise = PoseNoise(sd.xy_m, sd.yaw_deg, sd.seed + epoch)
        raster = self.draw_sd(pose, raw["city"], noise, [index])[0]
        return torch.from_numpy(np.asarray(raster, dtype=np.float32))

    def draw_sd(self, poses: np.ndarray, city: str, noise: PoseNoise, indices: Sequence[int]) -> np.ndarray:
        """SD rasters (N, C, H, W) of ``poses`` drawn with the cache's spec from the store of ``city``."""
        from sdprior.raster.sd import rasterize

        key = city if city in self._stores else next(iter(self._stores))
        sdmap = _store(*self._stores[key])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # far-pose warnings were given when the cache was built
            return rasterize(sdmap, poses, spec=self.spec, noise=noise, sample_indices=indices)

    # -- cached BEV -------------------------------------------------------------------------------------
    def bev_path(self, sample_id: str) -> Path:
        """``<bev_dir>/<sample_id>.npy``."""
        if self.bev_dir is None:
            raise DataError(f"cache {self.cache.path} was opened without cached BEV features")
        parts = Path(sample_id).parts
        if not parts or Path(sample_id).is_absolute() or ".." in parts:
            raise DataError(f"sample id {sample_id!r} cannot name a BEV feature file")
        return self.bev_dir / f"{sample_id}.npy"

    def _check_bev(self) -> None:
        if self.bev_dir is None or not self.bev_dir.is_dir():
            raise DataError(
                f"cached BEV features not found: {self.bev_dir} is not a directory "
                "(layout: <bev_dir>/<sample_id>.npy, (C, H, W) float16/float32)"
            )
        for sid in self.cache.sample_ids:
            path = self.bev_path(sid)
            if not os.path.isfile(path):
                raise DataError(f"no cached BEV features for sample {sid!r}: {path} is missing")
        self._bev(self.cache.sample_ids[0])  # shape check of the first

    def _bev(self, sample_id: str) -> torch.Tensor:
        path = self.bev_path(sample_id)
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise DataError(f"no cached BEV features for sample {sample_id!r}: {path} is missing") from None
        except (ValueError, OSError, EOFError) as exc:
            raise DataError(f"{path} is not a readable .npy array ({first_line(exc)})") from None
        h, w = self.grid.shape
        if array.ndim != 3 or array.shape[1:] != (h, w) or array.dtype not in (np.float16, np.float32):
            raise DataError(
                f"{path}: BEV features must be (C, {h}, {w}) float16/float32 on the cache grid; got "
                f"{tuple(array.shape)} {array.dtype}"
            )
        if self.bev_channels is not None and array.shape[0] != self.bev_channels:
            raise DataError(f"{path}: {array.shape[0]} BEV channels, the model expects {self.bev_channels}")
        return torch.from_numpy(np.array(array, dtype=np.float32))

    def describe(self) -> dict[str, Any]:
        """JSON-ready facts of the cache and of the inputs read with it (recorded in a run)."""
        return {
            "path": str(self.cache.path.resolve()),
            "samples": len(self),
            "samples_sha256": self.cache.manifest.get("samples_sha256"),
            "grid": self.grid.to_dict(),
            "sd_channels": self.sd_channels,
            "sd_mode": self.spec.channels,
            "arrays": list(self.cache.available),
            "bev_dir": str(self.bev_dir.resolve()) if self.bev_dir is not None else None,
            **({"points": True, "max_points": self.max_points} if self.points else {}),
            **({"cameras": list(self.cameras), "image_size": list(self.image_size)} if self.cameras else {}),
            **({"sd_tokens": True} if self.tokens else {}),
        }


def shift_poses(poses: np.ndarray, shift: Sequence[float]) -> np.ndarray:
    """City-frame poses (N, 3: x, y m, yaw deg) displaced by an ego-frame ``(dx forward, dy left, dyaw deg)``."""
    dx, dy, dyaw = (float(v) for v in shift)
    out = np.array(poses, dtype=np.float64, copy=True).reshape(-1, 3)
    yaw = np.radians(out[:, 2])
    c, s = np.cos(yaw), np.sin(yaw)
    out[:, 0] += c * dx - s * dy
    out[:, 1] += s * dx + c * dy
    out[:, 2] += dyaw
    return out
