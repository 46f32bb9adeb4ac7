"""`CacheDataset`: a map-style dataset over a training cache (torch-compatible, no torch import).

Only numpy is imported at module level (pyarrow when a dataset is opened), so ``from sdprior import
CacheDataset`` is cheap in every DataLoader worker and DDP rank.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, SupportsIndex

import numpy as np

from ..errors import CacheError
from ..grid import EgoGrid, PoseNoise, RasterSpec
from .config import CacheConfig
from .layout import (
    CAMERAS_NAME,
    LIDAR_NAME,
    SD_VECTORS_NAME,
    ArrayInfo,
    array_infos,
    chunk_array_path,
    chunk_done,
    configuration_digest,
    read_manifest,
)

if TYPE_CHECKING:
    from ..sensors.cameras import CameraFrame
    from ..sensors.recipe import LidarRecipe
    from ..vectors.sd import SDPatch, SDTokens
    from .cameras import CameraIndex
    from .lidar import LidarIndex
    from .sd_vectors import SDVectorIndex, TokenSettings

#: a sample as ``ds[i]`` returns it before ``transforms``: arrays, ``pose``, ``index``, ``sample_id``, ``city``
Sample = dict[str, Any]

#: torchgeo-style transform: takes the sample dict, returns what ``ds[i]`` gives (e.g. tensors, augmented)
Transform = Callable[[Sample], Any]


class CacheDataset:
    """Samples of a cache: ``ds[i]`` -> a dict with

    - one entry per cached array (``arrays``; default all): ``sd`` (C, H, W) uint8 (float32 for the
      ``distance`` channel mode), ``gt`` (3, H, W) uint8 0/1, ``instances`` (3, H, W) uint16 (0 background,
      1..k per class), ``directions`` (n_direction_classes + 1, H, W) uint8 0/1 (channel 0 background;
      bit-packed on disk, unpacked here);
    - ``points`` (N, 5) float32 when the cache was built with ``--lidar`` (and ``arrays`` is None or names
      ``points``): x, y, z (metres, the sample's ego frame: x forward, y left, z up), intensity (0..255),
      dt (s), read from the raw sweep files of the dataset root the cache records (``lidar_root``
      overrides it, for a dataset that moved); N varies per sample;
    - ``cameras`` (a dict, :meth:`read_cameras`) when the cache was built with ``--cameras`` (and
      ``arrays`` is None or names ``cameras``): the sample's images decoded from the dataset root the
      cache records (``camera_root`` overrides it) and their calibrations;
    - ``sd_points`` (P, K, 2) float32, ``sd_attributes`` (P, A) int64 and ``sd_mask`` (P,) bool when the
      cache was built with ``--sd-vectors`` (and ``arrays`` is None or names ``sd_vectors``): the
      sample's SD tokens (:meth:`read_sd_tokens`, at the pose the cached ``sd`` raster was drawn at);
    - ``pose`` (3,) float64: city x, y (metres), yaw (degrees CCW from east), the true (noise-free) pose;
    - ``index`` (int), ``sample_id`` (str) and ``city`` (str, ``""`` where unknown, so it collates).

    ``transforms`` (torchgeo style) is applied to that dict and ``ds[i]`` returns its result. With
    ``copy=True`` (default) arrays are writable plain ``np.ndarray`` copies; ``copy=False`` gives
    read-only views into the memory-mapped chunk (no copy; unpacked ``directions`` are always new
    arrays). Indices are integers (``int``, numpy integers, anything with ``__index__`` except bools).

    Implements ``__len__``/``__getitem__``, so it can be handed to ``torch.utils.data.DataLoader``
    directly. Chunks are opened by memory map on first use in each process, so reading sample i is O(1)
    and worker processes share the page cache. ``check_complete`` refuses a cache with unfinished chunks
    (or chunks of another configuration); it checks sizes, not hashes (``sdprior cache verify`` does).
    """

    def __init__(
        self,
        path: str | Path,
        arrays: Sequence[str] | None = None,
        transforms: Transform | None = None,
        check_complete: bool = True,
        copy: bool = True,
        lidar_root: str | Path | None = None,
        camera_root: str | Path | None = None,
    ) -> None:
        import pyarrow.parquet as pq

        self.path = Path(path)
        self.copy = copy
        self.transforms = transforms
        self.manifest = read_manifest(self.path)
        self._infos: dict[str, ArrayInfo] = array_infos(self.manifest)
        self.available: tuple[str, ...] = tuple(self._infos)
        if isinstance(arrays, str):
            arrays = [arrays]
        self.arrays: list[str] = list(arrays) if arrays is not None else list(self.available)
        #: whether the cache records LiDAR sweeps (``lidar.parquet``): :meth:`read_points` works
        self.has_points: bool = (self.path / LIDAR_NAME).is_file()
        self._lidar_root = None if lidar_root is None else Path(lidar_root)
        self._lidar: LidarIndex | None = None
        self._points_selected = self.has_points and (arrays is None or "points" in self.arrays)
        if "points" in self.arrays:
            if not self.has_points:
                raise CacheError(f"{self.path}: no points in this cache (build it with 'sdprior cache ... --lidar')")
            self.arrays.remove("points")
        #: whether the cache records camera images (``cameras.parquet``): :meth:`read_cameras` works
        self.has_cameras: bool = (self.path / CAMERAS_NAME).is_file()
        self._camera_root = None if camera_root is None else Path(camera_root)
        self._cameras: CameraIndex | None = None
        self._cameras_selected = self.has_cameras and (arrays is None or "cameras" in self.arrays)
        if "cameras" in self.arrays:
            if not self.has_cameras:
                raise CacheError(f"{self.path}: no cameras in this cache (build it with 'sdprior cache ... --cameras')")
            self.arrays.remove("cameras")
        #: whether the cache records SD vectors (``sd_vectors.parquet``): :meth:`read_sd_tokens` works
        self.has_sd_vectors: bool = (self.path / SD_VECTORS_NAME).is_file()
        self._sd_vectors: SDVectorIndex | None = None
        self._sd_vectors_selected = self.has_sd_vectors and (arrays is None or "sd_vectors" in self.arrays)
        if "sd_vectors" in self.arrays:
            if not self.has_sd_vectors:
                raise CacheError(
                    f"{self.path}: no SD vectors in this cache (build it with 'sdprior cache ... --sd-vectors')"
                )
            self.arrays.remove("sd_vectors")
        unknown = [a for a in self.arrays if a not in self._infos]
        if unknown:
            raise CacheError(
                f"{self.path}: no array {', '.join(unknown)} in this cache (it has {', '.join(self.available)})"
            )
        self.config = CacheConfig.from_dict(self.manifest["config"])
        index = pq.read_table(self.path / "index.parquet")
        self._chunk = index.column("chunk").to_numpy()
        self._offset = index.column("offset").to_numpy()
        self.poses: np.ndarray = np.column_stack([index.column(c).to_numpy() for c in ("x", "y", "yaw_deg")])
        self.sample_ids: list[str] = index.column("sample_id").to_pylist()
        self.cities: list[str] = [c or "" for c in index.column("city").to_pylist()]
        #: per sample, the HD map source its targets were drawn from (absolute path; None: none)
        self.hd_sources: list[str | None] = [s or None for s in index.column("hd_source").to_pylist()]
        if check_complete:
            n_chunks = self.manifest["n_chunks"]
            digest = configuration_digest(self.manifest)
            missing = [c for c in range(n_chunks) if not chunk_done(self.path, c, self._infos, digest)]
            if missing:
                raise CacheError(
                    f"{self.path}: cache incomplete ({len(missing)} of {n_chunks} chunks missing, "
                    f"first {missing[0]}); rerun the same 'sdprior cache' command to finish it"
                )
        self._maps: dict[tuple[str, int], np.ndarray] = {}

    # -- what the cache is -------------------------------------------------------------------------

    @property
    def spec(self) -> RasterSpec:
        """The raster spec of the SD priors (its grid and thickness are those of the HD targets too)."""
        return self.config.spec

    @property
    def grid(self) -> EgoGrid:
        """The ego grid of every array (H, W = ``grid.shape``)."""
        return self.config.spec.grid

    @property
    def noise(self) -> PoseNoise:
        """The pose noise the SD priors were drawn with (the HD targets and ``pose`` are noise-free)."""
        return self.config.noise

    @property
    def store_paths(self) -> dict[str, Path]:
        """City -> the SD-map store its samples' priors were drawn from (absolute path at build time;
        ``"unknown"`` for a store without a city serving samples without one)."""
        return {city: Path(info["path"]) for city, info in self.manifest["stores"].items()}

    @property
    def selection(self) -> dict[str, Any] | None:
        """How the samples were selected, as the build recorded it (``None`` for a cache built from bare
        poses, or before caches recorded it): ``source`` (``nuscenes``, ``av2``, ``poses``,
        ``lane_poses``) and its options -- for nuScenes ``dataroot``, ``version``, ``split`` (with
        ``split_scenes`` and ``split_source``) or ``scenes_file`` (``path``, ``sha256``), and ``scenes``
        (the scene names, ``None`` for every scene)."""
        return self.manifest.get("selection")

    def has(self, name: str) -> bool:
        """Whether ``ds[i]`` carries the array ``name`` (it is in the cache and selected by ``arrays``)."""
        return (
            name in self.arrays
            or (name == "points" and self._points_selected)
            or (name == "cameras" and self._cameras_selected)
            or (name == "sd_vectors" and self._sd_vectors_selected)
        )

    @property
    def lidar_root(self) -> Path | None:
        """The dataset root the sweep files are read from (``None`` without LiDAR)."""
        if not self.has_points:
            return None
        return self._lidar_root if self._lidar_root is not None else self._lidar_index().root

    def _lidar_index(self) -> LidarIndex:
        if self._lidar is None:
            from .lidar import LidarIndex

            self._lidar = LidarIndex(self.path / LIDAR_NAME, len(self), self.manifest.get("samples_sha256"))
        return self._lidar

    def lidar_recipe(self, i: SupportsIndex) -> LidarRecipe:
        """The :class:`~sdprior.sensors.LidarRecipe` of sample ``i`` (its sweep files and transforms)."""
        if not self.has_points:
            raise CacheError(f"{self.path}: no points in this cache (build it with 'sdprior cache ... --lidar')")
        return self._lidar_index().recipe(self._row(i))

    def read_points(self, i: SupportsIndex) -> np.ndarray:
        """Sample ``i``'s points (N, 5) float32: x, y, z, intensity, dt (see the class docstring)."""
        from ..sensors.recipe import read_recipe

        recipe = self.lidar_recipe(i)
        root = self.lidar_root
        assert root is not None
        return read_recipe(recipe, root)

    @property
    def camera_root(self) -> Path | None:
        """The dataset root the images are read from (``None`` without cameras)."""
        if not self.has_cameras:
            return None
        return self._camera_root if self._camera_root is not None else self._camera_index().root

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The cameras every sample records, in order (``()`` without cameras)."""
        return self._camera_index().cameras if self.has_cameras else ()

    def _camera_index(self) -> CameraIndex:
        if self._cameras is None:
            from .cameras import CameraIndex

            self._cameras = CameraIndex(self.path / CAMERAS_NAME, len(self), self.manifest.get("samples_sha256"))
        return self._cameras

    def camera_frames(self, i: SupportsIndex) -> list[CameraFrame]:
        """Sample ``i``'s :class:`~sdprior.sensors.cameras.CameraFrame` per camera (no image read)."""
        if not self.has_cameras:
            raise CacheError(f"{self.path}: no cameras in this cache (build it with 'sdprior cache ... --cameras')")
        return self._camera_index().frames(self._row(i), self.camera_root)

    def read_cameras(self, i: SupportsIndex, size: tuple[int, int] | None = None) -> dict[str, Any]:
        """Sample ``i``'s cameras: ``images`` (Ncam, H, W, 3) uint8 RGB at their original size -- a list of
        (H_k, W_k, 3) arrays instead when the cameras' sizes differ (Argoverse 2's portrait
        ring_front_center) --, ``intrinsics`` (Ncam, 3, 3) float64 pixels of those images,
        ``sample_ego_from_camera`` (Ncam, 4, 4) camera -> the sample's ego frame (ego motion included),
        ``ego_from_camera`` (Ncam, 4, 4) the calibration alone, ``names`` (list of str), ``sizes``
        (Ncam, 2) int64 (width, height). Frames: :mod:`sdprior.sensors.cameras`.

        ``size`` = (width, height): every image resized to it (always stacked) with its intrinsic adjusted,
        through a reduced JPEG decode where that is large enough
        (:func:`~sdprior.sensors.images.read_resized`: 1600x900 to 352x128 about 5x faster than a full
        decode and a resize). ``ds[i]["cameras"]`` is at the original size."""
        from .cameras import read_sample_cameras

        return read_sample_cameras(self.camera_frames(i), size)

    def _sd_vector_index(self) -> SDVectorIndex:
        if not self.has_sd_vectors:
            raise CacheError(
                f"{self.path}: no SD vectors in this cache (build it with 'sdprior cache ... --sd-vectors')"
            )
        if self._sd_vectors is None:
            from .sd_vectors import SDVectorIndex

            self._sd_vectors = SDVectorIndex(
                self.path / SD_VECTORS_NAME, len(self), self.manifest.get("samples_sha256")
            )
        return self._sd_vectors

    def read_sd_vectors(self, i: SupportsIndex, offset: Any = None) -> SDPatch:
        """Sample ``i``'s SD pieces with their attribute codes (:class:`~sdprior.vectors.sd.SDPatch`: (K, 2)
        float64 ego points, x forward, y left, metres; (P, A) int64 codes of
        :data:`~sdprior.vectors.sd.SD_ATTRIBUTES`), cut to the patch.

        ``offset`` (dx forward, dy left metres, dyaw degrees CCW): seen from the sample's recorded pose
        moved by it in its own frame -- what ``PoseNoise(...).offsets([i])[0]`` draws for online noise,
        or a fixed shift; ``None``: the cache's own build noise (the pose its ``sd`` raster was drawn at).
        Exact while the offset moves the patch corners by no more than the margin the pieces were kept
        with (a :class:`~sdprior.vectors.sd.MarginWarning` otherwise)."""
        row = self._row(i)
        index = self._sd_vector_index()
        if offset is None:
            offset = self.noise.offsets([row])[0]
        return index.vectors(row, offset, self.grid)

    def read_sd_tokens(self, i: SupportsIndex, offset: Any = None) -> SDTokens:
        """Sample ``i``'s SD tokens (:class:`~sdprior.vectors.sd.SDTokens`: (P, K, 2) float32 points, (P, A)
        int64 attributes, (P,) bool mask, the number dropped; P = the cache's cap) made with the cache's
        token settings from :meth:`read_sd_vectors` ``(i, offset)``."""
        return self._sd_vector_index().tokens_of(self.read_sd_vectors(i, offset))

    @property
    def sd_token_settings(self) -> TokenSettings | None:
        """How the cache's tokens are made (points per token, metres per token, cap); ``None`` without."""
        return self._sd_vector_index().tokens if self.has_sd_vectors else None

    def array_info(self, name: str) -> ArrayInfo:
        """Per-sample dtype and shape of array ``name`` as ``ds[i]`` returns it, and its on-disk encoding."""
        if name not in self._infos:
            raise CacheError(f"{self.path}: no array {name} in this cache (it has {', '.join(self.available)})")
        return self._infos[name]

    def __repr__(self) -> str:
        return f"CacheDataset({str(self.path)!r}, {len(self)} samples, arrays={self.arrays})"

    # -- reading -----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._chunk)

    def _array(self, name: str, chunk: int) -> np.ndarray:
        key = (name, chunk)
        mapped = self._maps.get(key)
        if mapped is None:
            try:
                # a plain ndarray over the map (it keeps the map open): indexing it skips np.memmap's
                # Python-level bookkeeping, and samples come out as plain ndarrays
                mapped = np.load(chunk_array_path(self.path, name, chunk), mmap_mode="r").view(np.ndarray)
            except FileNotFoundError:
                raise CacheError(f"{self.path}: chunk {chunk} is missing; rerun 'sdprior cache'") from None
            self._maps[key] = mapped
        return mapped

    def _row(self, i: object) -> int:
        if isinstance(i, (bool, np.bool_)):
            raise TypeError(f"CacheDataset indices must be integers, not bool ({i!r})")
        try:
            row = operator.index(i)  # type: ignore[arg-type]
        except TypeError:
            raise TypeError(
                f"CacheDataset indices must be integers (int or numpy integer); got {type(i).__name__} {i!r}"
            ) from None
        n = len(self._chunk)
        if not -n <= row < n:
            raise IndexError(f"sample index {row} out of range for a cache of {n} samples")
        return row % n

    def __getitem__(self, i: SupportsIndex) -> Any:
        row = self._row(i)
        chunk, offset = int(self._chunk[row]), int(self._offset[row])
        item: Sample = {}
        for name in self.arrays:
            info = self._infos[name]
            stored = self._array(name, chunk)[offset]
            if info.encoding != "raw":
                item[name] = info.decode(stored)
            else:
                item[name] = stored.copy() if self.copy else stored
        if self._points_selected:
            item["points"] = self.read_points(row)
        if self._cameras_selected:
            item["cameras"] = self.read_cameras(row)
        if self._sd_vectors_selected:
            tokens = self.read_sd_tokens(row)
            item["sd_points"], item["sd_attributes"], item["sd_mask"] = tokens.points, tokens.attributes, tokens.mask
        item["pose"] = self.poses[row].copy()
        item["index"] = row
        item["sample_id"] = self.sample_ids[row]
        item["city"] = self.cities[row]
        return item if self.transforms is None else self.transforms(item)

    def __getstate__(self) -> dict[str, Any]:  # memory maps are reopened in each worker process
        state = dict(self.__dict__)
        state["_maps"] = {}
        return state
