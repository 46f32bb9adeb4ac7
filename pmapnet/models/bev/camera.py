"""``camera``: P-MapNet's camera BEV branch (HDMapNet's ``HDMapNet_cam``), in pure PyTorch on the
model's own grid.

Input (:func:`pmapnet.data.cameras` puts these in the batch, in the order of ``model.camera.cameras``):

- ``batch["images"]`` (B, N, 3, h, w) uint8 RGB (or float already normalised), resized to
  ``model.camera.image_size`` (P-MapNet: 128 x 352); uint8 is normalised here with ImageNet's mean and
  standard deviation, as the reference's loader does;
- ``batch["cam_to_ego"]`` (B, N, 4, 4) float: camera frame (x right, y down, z forward, metres) → the
  SAMPLE's ego frame (x forward, y left, z up), each camera through its own ego pose
  (``sdprior``'s ``sample_ego_from_camera``);
- ``batch["intrinsics"]`` (B, N, 3, 3): the resized images' intrinsics. The reference branch does not use
  them (its projection is extrinsic only, see 3.); they are checked and passed for plug-ins.

1. **Image features** (:class:`CamEncode`): EfficientNet-B0's stem and 16 MBConv blocks (the
   ``efficientnet_pytorch`` 0.7.1 implementation, the reference's own; torchvision is not an option here:
   its only wheels for torch 2.13 are CUDA builds that do not import beside the CPU torch), the 1/32
   stage (320 ch) upsampled and concatenated with the 1/16 stage (112 ch), two 3x3 conv + BN + ReLU
   → C channels at 1/16 of the image (8 x 22). The classifier head (``_conv_head``, ``_fc``), which the
   reference builds but never runs, is dropped. Pretrained weights come only from a file the user gives
   (``model.camera.weights``); otherwise random initialisation, with a warning.
2. **View transformation** (:class:`ViewTransformation`, HDMapNet's): per camera an MLP on each channel's
   flattened feature map, Linear(h/16 · w/16 → Hb·Wb) + ReLU + Linear(Hb·Wb → Hb·Wb) + ReLU, giving a
   top-down map of Hb x Wb = (H/5) x (W/5) cells in that camera's own frame.
3. **Extrinsic ground projection** (:class:`GroundProjection`; HDMapNet's ``IPM(extrinsic=True)``): every
   cell centre of the model's grid on the ego plane z = 0 goes into each camera's frame
   (``cam_to_ego``⁻¹); its lateral x_c and depth z_c (metres) index that camera's top-down map, row
   x_c/s + Hb/2, column z_c/s - Wb/8 (bilinear, 0 outside: points behind a camera or beyond its map see
   nothing); the cameras are merged by a maximum. s, the top-down cell, is the reference's 1 m at
   120 x 60 m and 240 x 60 m (in general X / (1.5 Wb)). As the reference, the lookup is made at half the
   grid's resolution and upsampled x2 (bilinear, corners aligned), ~4x fewer samples.

Differences from the reference (``model/hdmapnet.py``, ``model/utils/homography.py``):

- the projection lands **on the model's grid**: the reference projects onto a fixed
  ±60 x ±30 m grid at 0.6 m (±120 x ±60 m at 240 m) and upsamples it x2, so at its 60 x 30 m setting the
  camera map covers twice the patch and is misaligned with the LiDAR map and the labels; here s scales
  with the patch (0.5 m at 60 x 30 m), which is the reference's geometry at its own 120 m scale;
- the coarse (half-resolution) lookup's points upsample exactly onto cell centres (the reference's
  ``linspace`` runs from edge to edge);
- no hard-coded ``.cuda()``: any device.

``variant``: ``reference`` — P-MapNet's structure and size (6 cameras, 128 x 352 images, 64 channels,
120 x 60 m @ 0.3 m: CamEncode 3,881,340 + view MLPs 64,857,600 = 68,738,940 parameters; P-MapNet's module
has 70,432,100, the 1,693,160 more being the unused classifier head). The parameters and buffers
have P-MapNet's names and shapes (``camencode.trunk._blocks...``, ``view_fusion.hw_mat.i...``; tested
against the key list of its own classes, fixtures/pmapnet), the head's excepted. ``fast``: EfficientNet at half
width and half depth (width/depth coefficients 0.5) and ONE view MLP shared by all cameras, through
``view_hidden`` (512) hidden units: Linear(fv → hidden) + ReLU + Linear(hidden → Hb·Wb) + ReLU; same
inputs and outputs. A shared MLP is one mapping for every camera: where the cameras' intrinsics differ
(nuScenes' CAM_BACK is wider) it cannot tell them apart.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sdprior.errors import first_line
from sdprior.grid import EgoGrid

from ...config import CameraConfig, ModelConfig
from ...errors import ConfigError, DataError
from .base import BEVSource

#: ImageNet mean and standard deviation (RGB, 0-1 scale): the reference's ``normalize_img``
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: the image feature map is 1/16 of the image (EfficientNet's 1/16 stage)
FEATURE_STRIDE = 16
#: EfficientNet-B0's keys of the classifier head that :class:`CamEncode` does not build
_HEAD_KEYS = ("_conv_head.", "_bn1.", "_fc.")
#: (width, depth) coefficients of the trunk per variant
TRUNK_SCALING = {"reference": (1.0, 1.0), "fast": (0.5, 0.5)}


def _efficientnet(width: float, depth: float) -> nn.Module:
    try:
        from efficientnet_pytorch import EfficientNet
    except ImportError:
        raise ConfigError(
            "the camera BEV source needs efficientnet_pytorch: pip install efficientnet-pytorch==0.7.1 "
            "(in pmapnet's 'model' extra)",
            key="model.bev_source",
        ) from None
    # drop_connect 0.2 and the B0 block list as the reference's from_pretrained("efficientnet-b0")
    net: nn.Module = EfficientNet.from_name("efficientnet-b0", width_coefficient=width, depth_coefficient=depth)
    for name in ("_conv_head", "_bn1", "_fc", "_avg_pooling", "_dropout"):
        if hasattr(net, name):
            delattr(net, name)  # the classifier head: never run by the BEV branch
    return net


class Up(nn.Module):
    """The reference's ``Up``: ``x1`` upsampled (bilinear, corners aligned) to ``x2``'s size, concatenated
    after ``x2``, then two 3x3 conv + BN + ReLU to ``c_out``."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        x1 = F.interpolate(x1, size=x2.shape[-2:], mode="bilinear", align_corners=True)
        return self.conv(torch.cat([x2, x1], dim=1))


class CamEncode(nn.Module):
    """Image features (B, C, h/16, w/16) of images (B, 3, h, w) (see the module docstring, 1.)."""

    def __init__(self, channels: int, width: float = 1.0, depth: float = 1.0) -> None:
        super().__init__()
        self.trunk = _efficientnet(width, depth)
        blocks: Any = self.trunk._blocks
        strides = [_stride(b) for b in blocks]
        # the last block of the 1/16 stage and the last block overall give reduction_4 and reduction_5
        self._r4 = max(i for i in range(len(blocks)) if math.prod(strides[: i + 1]) * 2 <= FEATURE_STRIDE)
        c4 = int(blocks[self._r4]._block_args.output_filters)
        c5 = int(blocks[-1]._block_args.output_filters)
        self.up1 = Up(c4 + c5, channels)

    def forward(self, x: Tensor) -> Tensor:
        t: Any = self.trunk
        x = t._swish(t._bn0(t._conv_stem(x)))
        rate = t._global_params.drop_connect_rate or 0.0
        r4 = x
        for i, block in enumerate(t._blocks):
            x = block(x, drop_connect_rate=rate * i / len(t._blocks))
            if i == self._r4:
                r4 = x
        return self.up1(x, r4)

    def load_trunk(self, path: str | os.PathLike[str]) -> None:
        """Trunk weights from ``path``: an EfficientNet-B0 state dict (efficientnet_pytorch's file, or one
        whose keys carry a ``camencode.trunk.`` / ``trunk.`` prefix, e.g. a P-MapNet checkpoint's
        ``model`` / ``state_dict``); the classifier head's keys are ignored. One-line ConfigError when the
        file is missing, unreadable or does not fit the trunk."""
        where = Path(path)
        key = "model.camera.weights"
        if not where.is_file():
            raise ConfigError(f"EfficientNet weights file not found: {where}", key=key)
        try:
            raw = torch.load(where, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch.load raises many kinds on a bad file
            raise ConfigError(f"{where} is not a readable torch weights file ({first_line(exc)})", key=key) from None
        state = _trunk_state(raw)
        own = self.trunk.state_dict()
        missing = [k for k in own if k not in state]
        if missing:
            raise ConfigError(
                f"{where} is not an EfficientNet-B0 state dict of this trunk: {len(missing)} of its "
                f"{len(own)} tensors are missing (first: {missing[0]!r})",
                key=key,
            )
        wrong = [k for k in own if tuple(state[k].shape) != tuple(own[k].shape)]
        if wrong:
            k = wrong[0]
            raise ConfigError(
                f"{where}: {k} is {tuple(state[k].shape)}, the trunk's is {tuple(own[k].shape)} (the fast "
                "variant's half-width trunk cannot take EfficientNet-B0 weights)",
                key=key,
            )
        self.trunk.load_state_dict({k: state[k] for k in own})


def _stride(block: Any) -> int:
    s = block._block_args.stride
    return int(s[0] if isinstance(s, (list, tuple)) else s)


def _trunk_state(raw: object) -> dict[str, Tensor]:
    """The EfficientNet keys of a loaded weights object (prefixes stripped, head keys dropped)."""
    if isinstance(raw, dict):
        for wrapper in ("state_dict", "model"):
            if isinstance(raw.get(wrapper), dict):
                raw = raw[wrapper]
                break
    if not isinstance(raw, dict):
        return {}
    out: dict[str, Tensor] = {}
    for name, value in raw.items():
        if not isinstance(name, str) or not isinstance(value, Tensor):
            continue
        for prefix in ("module.", "camencode.trunk.", "trunk."):
            if name.startswith(prefix):
                name = name[len(prefix) :]
        if not name.startswith(_HEAD_KEYS):
            out[name] = value
    return out


def _view_mlp(fv: int, hidden: int, bv: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(fv, hidden), nn.ReLU(), nn.Linear(hidden, bv), nn.ReLU())


class ViewTransformation(nn.Module):
    """Image feature maps (B, N, C, hf, wf) → per-camera top-down maps (B, N, C, Hb, Wb): an MLP on each
    channel's flattened map, one per camera (``shared`` False: HDMapNet's, hidden = Hb·Wb) or one for all
    (``shared``: hidden ``hidden``)."""

    def __init__(
        self, fv_size: tuple[int, int], bv_size: tuple[int, int], n_views: int, shared: bool = False, hidden: int = 0
    ) -> None:
        super().__init__()
        self.fv_size, self.bv_size, self.n_views, self.shared = fv_size, bv_size, n_views, shared
        fv, bv = fv_size[0] * fv_size[1], bv_size[0] * bv_size[1]
        width = hidden if shared and hidden > 0 else bv
        self.hw_mat = nn.ModuleList([_view_mlp(fv, width, bv) for _ in range(1 if shared else n_views)])

    def forward(self, feat: Tensor) -> Tensor:
        b, n, c, h, w = feat.shape
        flat = feat.reshape(b, n, c, h * w)
        if self.shared:
            out = self.hw_mat[0](flat)
        else:
            out = torch.stack([self.hw_mat[i](flat[:, i]) for i in range(n)], dim=1)
        return out.view(b, n, c, *self.bv_size)


class GroundProjection(nn.Module):
    """Per-camera top-down maps (B, N, C, Hb, Wb) → the BEV map (B, C, H, W) on ``grid`` (the module
    docstring, 3.): each cell centre on the ego plane z = 0 in each camera's frame, looked up at row
    x_c/s + Hb/2, column z_c/s - Wb/8 (bilinear, zeros outside), maximum over the cameras. ``cell_m``:
    s in metres (0: X / (1.5 Wb), the reference's 1 m at 120 x 60 m). ``upsample``: as the reference, the
    lookup is made on a grid ``upsample`` times coarser (points evenly spaced from the first to the last
    cell centre) and bilinearly upsampled (corners aligned) onto the grid's cell centres: ~4x fewer samples
    at 2, a small loss since a top-down cell (1 m) spans several grid cells (0.3 m); 1: every cell."""

    def __init__(self, grid: EgoGrid, bv_size: tuple[int, int], cell_m: float = 0.0, upsample: int = 2) -> None:
        super().__init__()
        self.grid, self.bv_size = grid, bv_size
        self.cell_m = float(cell_m) if cell_m > 0 else grid.range_x / (1.5 * bv_size[1])
        h, w = grid.shape
        self.coarse = (min(h, max(2, -(-h // upsample))), min(w, max(2, -(-w // upsample))))
        r = float(grid.resolution)
        # fine cell centres at index i: -X/2 + (i + 0.5) r; coarse point k sits at fine index k (W-1)/(w_c-1)
        fx = torch.linspace(0, w - 1, self.coarse[1], dtype=torch.float64) if w > 1 else torch.zeros(1)
        fy = torch.linspace(0, h - 1, self.coarse[0], dtype=torch.float64) if h > 1 else torch.zeros(1)
        x = -grid.range_x / 2 + (fx.double() + 0.5) * r
        y = -grid.range_y / 2 + (fy.double() + 0.5) * r
        yy, xx = torch.meshgrid(y, x, indexing="ij")
        plane = torch.stack([xx, yy, torch.zeros_like(xx), torch.ones_like(xx)], dim=-1).reshape(-1, 4)
        self.register_buffer("plane", plane.to(torch.float32), persistent=False)

    def sample_grid(self, cam_to_ego: Tensor) -> Tensor:
        """(B·N, Hc, Wc, 2) ``grid_sample`` coordinates (x: column, y: row, -1..1, corners aligned) of the
        coarse grid's points in each camera's top-down map, from ``cam_to_ego`` (B, N, 4, 4)."""
        b, n = cam_to_ego.shape[:2]
        hb, wb = self.bv_size
        ego_to_cam = torch.linalg.inv(cam_to_ego.to(torch.float64)).to(torch.float32)
        plane: Tensor = self.plane  # type: ignore[assignment]
        cam = torch.einsum("bnij,pj->bnpi", ego_to_cam, plane.to(cam_to_ego.device))
        row = cam[..., 0] / self.cell_m + hb / 2
        col = cam[..., 2] / self.cell_m - wb / 8
        gx = 2 * col / max(wb - 1, 1) - 1
        gy = 2 * row / max(hb - 1, 1) - 1
        return torch.stack([gx, gy], dim=-1).reshape(b * n, *self.coarse, 2)

    def forward(self, views: Tensor, cam_to_ego: Tensor) -> Tensor:
        with torch.autocast(views.device.type, enabled=False):
            return self._project(views, cam_to_ego)

    def _project(self, views: Tensor, cam_to_ego: Tensor) -> Tensor:
        b, n = views.shape[:2]
        dtype = views.dtype
        # float32 sampling coordinates and values whatever the autocast dtype (bf16 would move them by
        # up to ~0.2 top-down cells)
        views = views.float()
        coords = self.sample_grid(cam_to_ego).view(b, n, *self.coarse, 2)
        out: Tensor | None = None
        for i in range(n):  # a running maximum: one camera's (B, C, H, W) at a time, not all N at once
            sampled = F.grid_sample(
                views[:, i], coords[:, i], mode="bilinear", padding_mode="zeros", align_corners=True
            )
            out = sampled if out is None else torch.maximum(out, sampled)
        assert out is not None
        if self.coarse != tuple(self.grid.shape):
            out = F.interpolate(out, size=self.grid.shape, mode="bilinear", align_corners=True)
        return out.to(dtype)


class CameraBEV(BEVSource):
    """The camera BEV source (``bev_source = "camera"``): images + calibrations of N cameras → BEV map
    (B, C, H, W) on ``grid`` (see the module docstring). ``cameras``: the camera slots' names (their
    number is N); ``image_size``: (h, w) of the batch's images; ``weights``: EfficientNet-B0 trunk weights
    file, loaded by :meth:`init_pretrained` (a fresh training run calls it); ``view_downsample``: the
    top-down maps are (H, W) / this; ``view_hidden``: the fast variant's shared MLP width."""

    requires: ClassVar[tuple[str, ...]] = ("images", "intrinsics", "cam_to_ego")

    def __init__(
        self,
        channels: int,
        grid: EgoGrid,
        variant: str = "reference",
        cameras: tuple[str, ...] = CameraConfig().cameras,
        image_size: tuple[int, int] = (128, 352),
        weights: str = "",
        view_downsample: int = 5,
        view_hidden: int = 512,
    ) -> None:
        super().__init__(channels=channels, grid=grid)
        if variant not in TRUNK_SCALING:
            raise ValueError(f"unknown camera variant {variant!r}; use one of {', '.join(TRUNK_SCALING)}")
        self.variant, self.cameras, self.image_size, self.weights = variant, tuple(cameras), image_size, weights
        h, w = grid.shape
        bv_size = (max(1, h // view_downsample), max(1, w // view_downsample))
        fv_size = (-(-image_size[0] // FEATURE_STRIDE), -(-image_size[1] // FEATURE_STRIDE))
        self.camencode = CamEncode(channels, *TRUNK_SCALING[variant])
        self.view_fusion = ViewTransformation(
            fv_size, bv_size, len(self.cameras), shared=variant == "fast", hidden=view_hidden
        )
        self.ipm = GroundProjection(grid, bv_size)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_config(cls, cfg: ModelConfig, grid: EgoGrid) -> CameraBEV:
        """``cfg.camera`` (variant: ``cfg.camera.variant``, else ``cfg.variant``) with C = ``cfg.bev_channels``."""
        cam = cfg.camera
        return cls(
            cfg.bev_channels,
            grid,
            cam.variant or cfg.variant,
            cam.cameras,
            cam.image_size,
            cam.weights,
            cam.view_downsample,
            cam.view_hidden,
        )

    def init_pretrained(self) -> None:
        """The trunk's weights from ``weights`` (a fresh run's start); without a file, a one-line warning
        that the trunk starts from random weights."""
        if self.weights:
            self.camencode.load_trunk(self.weights)
        else:
            warnings.warn(
                "model.camera.weights is not set: the camera trunk (EfficientNet) starts from random weights "
                "(P-MapNet starts from ImageNet weights; nothing is downloaded here)",
                stacklevel=2,
            )

    def normalise(self, images: Tensor) -> Tensor:
        """(B·N, 3, h, w) float input of the trunk: uint8 RGB scaled to 0-1 and ImageNet-normalised;
        floating images are taken as already normalised."""
        if images.dtype == torch.uint8:
            mean: Tensor = self.mean  # type: ignore[assignment]
            std: Tensor = self.std  # type: ignore[assignment]
            return (images.to(mean.dtype) / 255.0 - mean) / std
        return images.to(torch.float32)

    def check(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(images (B, N, 3, h, w), cam_to_ego (B, N, 4, 4)) of ``batch``, shapes checked (one-line DataError)."""
        for key in self.requires:
            if key not in batch:
                raise DataError(
                    f"bev_source 'camera' needs batch[{key!r}]; build the cache with 'sdprior cache ... --cameras'"
                )
        images, calib, intr = batch["images"], batch["cam_to_ego"], batch["intrinsics"]
        n = len(self.cameras)
        h, w = self.image_size
        if images.dim() != 5 or tuple(images.shape[1:]) != (n, 3, h, w):
            raise DataError(
                f"batch['images'] must be (B, {n}, 3, {h}, {w}) (model.camera.cameras, model.camera.image_size); "
                f"got {tuple(images.shape)}"
            )
        b = images.shape[0]
        if tuple(calib.shape) != (b, n, 4, 4):
            raise DataError(f"batch['cam_to_ego'] must be ({b}, {n}, 4, 4); got {tuple(calib.shape)}")
        if tuple(intr.shape) != (b, n, 3, 3):
            raise DataError(f"batch['intrinsics'] must be ({b}, {n}, 3, 3); got {tuple(intr.shape)}")
        return images, calib

    def features(self, images: Tensor) -> Tensor:
        """Image features (B, N, C, h/16, w/16) of images (B, N, 3, h, w)."""
        b, n = images.shape[:2]
        x = self.camencode(self.normalise(images.flatten(0, 1)))
        return x.reshape(b, n, *x.shape[1:])

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        images, cam_to_ego = self.check(batch)
        views = self.view_fusion(self.features(images))
        return self.ipm(views, cam_to_ego.to(torch.float32))
