"""``lidar``: PointPillars on LiDAR points, as P-MapNet/HDMapNet build it (their ``PointPillarEncoder``),
in pure PyTorch and without the reference's quirks.

Input: ``batch["points"]`` (B, N, 5) float32 — x, y, z, intensity, dt in the sample's ego frame (x
forward, y left, z up, metres; dt seconds) — and ``batch["points_mask"]`` (B, N) (1 = a real point, 0 =
padding; absent = every point is real), as :func:`pmapnet.data.collate.collate_batch` pads them.

1. **Pillars** on the model's own BEV grid (:class:`sdprior.EgoGrid`, one z cell ``z_range_m``): point
   (x, y) falls in row ``floor((y + Y/2)/r)``, column ``floor((x + X/2)/r)`` — the sdprior raster layout, so
   the pooled map is already (H lateral rows, W forward columns) (the reference builds (x, y) and
   transposes).
2. **Per-point features (15)**: the 5 input channels, the pillar's point count, xyz minus the pillar's
   centroid, the centroid, xyz minus the pillar's centre (z centre: the middle of ``z_range_m``).
3. **PointNet**: Conv1d 15 → w (kernel 1) + BatchNorm1d + ReLU, then the **mean** over each pillar's
   points (``Tensor.index_add_`` sums ÷ counts: equal to ``torch_scatter.scatter_mean``, gradients
   included, and as fast on the CPU — SENSORS_AND_PROTOCOLS.md §1), pooled straight into the
   channels-last layout the fast trunk runs in.
4. **2-D trunk** (:class:`ReferenceTrunk`: blocks w×2 s1 / 2w×3 s2 / 4w×3 s2, each upsampled back and
   concatenated, 7w → 4w → 2w → C; w = 64 gives P-MapNet's 448 → 256 → 128 → C; or :class:`FastTrunk`).

Differences from the reference (its quirks, ``model/utils/voxel.py`` and ``pointpillar.py``):

- **padding never counts**: the reference gives padded and out-of-range points pillar 0 and still counts
  them in that pillar's mean and centroid (diluting cell 0), and feeds them to the PointNet's batch norm.
  Here only the valid points (mask 1, finite, inside the grid and the z range) reach the PointNet, its
  batch statistics and any pillar: extra padded points change nothing.
- **floor, not truncation toward zero**: the reference's ``.int()`` puts points up to one cell below the
  grid's lower x/y/z bound into the first cell; here they are outside.
- **truncation** of large clouds is the data loader's (``data.max_points``, a seeded uniform subsample
  across sweeps, :func:`pmapnet.data.points.cap_points`), not "keep the first 81,920", which cuts the
  older sweeps first.

``variant``: ``reference`` — P-MapNet's structure and size (``w`` = 64, C = 128: 4,040,000 parameters,
the count of its ``PointPillarEncoder``; its parameters are P-MapNet's ``pp.`` ones with the 2-D part under
``trunk.`` and every 2-D kernel transposed, since the reference convolves the (x, y) grid and we the (y, x)
raster: given those weights it computes the same map, to 2e-7, ``benchmarks/lidar_encoder.py``) — or ``fast``
(:class:`FastTrunk`, same inputs and outputs).
"""

from __future__ import annotations

from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sdprior.grid import EgoGrid

from ...config import LidarConfig, ModelConfig
from ...errors import DataError
from .base import BEVSource

#: per-point feature channels the PointNet reads
POINT_FEATURES = 15
#: input channels of a point: x, y, z, intensity, dt
POINT_CHANNELS = 5


def _conv_bn_relu(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> list[nn.Module]:
    return [
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    ]


class PillarBlock(nn.Module):
    """``layers`` 3×3 conv + BN + ReLU, the first with ``stride`` (the reference's ``PillarBlock``)."""

    def __init__(self, c_in: int, c_out: int, layers: int, stride: int) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        for i in range(layers):
            mods += _conv_bn_relu(c_in if i == 0 else c_out, c_out, stride if i == 0 else 1)
        self.layers = nn.Sequential(*mods)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class PointNet(nn.Module):
    """Conv1d ``c_in`` → ``c_out`` (kernel 1, no bias) + BatchNorm1d + ReLU over the valid points only
    (the reference's ``PointNet``, same parameters; the kernel-1 conv is applied as the equal matrix
    product on (M, c_in) rows)."""

    def __init__(self, c_in: int = POINT_FEATURES, c_out: int = 64) -> None:
        super().__init__()
        self.pointnet = nn.Sequential(
            nn.Conv1d(c_in, c_out, 1, bias=False), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True)
        )

    def forward(self, features: Tensor) -> Tensor:
        """(M, c_in) features of M valid points → (M, c_out)."""
        conv, norm, act = self.pointnet
        weight = conv.weight
        assert isinstance(weight, Tensor)
        return act(norm(F.linear(features, weight[..., 0])))


class Pillars:
    """Which pillar of ``grid`` each point falls in (see the module docstring), z cell ``z_range``."""

    def __init__(self, grid: EgoGrid, z_range: tuple[float, float]) -> None:
        self.grid = grid
        self.h, self.w = grid.shape
        self.res = float(grid.resolution)
        self.x0, self.y0 = -grid.range_x / 2, -grid.range_y / 2
        self.z0, self.z1 = float(z_range[0]), float(z_range[1])

    @property
    def cells(self) -> int:
        return self.h * self.w

    def assign(self, points: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """(flat pillar index (B, N) int64 ``row · W + col``, valid (B, N) bool) of ``points`` (B, N, ≥3)."""
        xyz = points[..., :3]
        col = torch.floor((xyz[..., 0] - self.x0) / self.res)
        row = torch.floor((xyz[..., 1] - self.y0) / self.res)
        z = xyz[..., 2]
        valid = (col >= 0) & (col < self.w) & (row >= 0) & (row < self.h) & (z >= self.z0) & (z < self.z1)
        valid &= torch.isfinite(points).all(dim=-1)
        if mask is not None:
            valid &= mask.to(torch.bool)
        index = (row.clamp(0, self.h - 1) * self.w + col.clamp(0, self.w - 1)).to(torch.int64)
        return torch.where(valid, index, torch.zeros_like(index)), valid

    def centres(self, index: Tensor) -> Tensor:
        """(M, 3) pillar centres (metres, ego frame) of flat indices (M,)."""
        row = torch.div(index, self.w, rounding_mode="floor")
        col = index - row * self.w
        cx = self.x0 + (col.to(torch.float32) + 0.5) * self.res
        cy = self.y0 + (row.to(torch.float32) + 0.5) * self.res
        cz = torch.full_like(cx, 0.5 * (self.z0 + self.z1))
        return torch.stack([cx, cy, cz], dim=-1)


def scatter_mean(values: Tensor, index: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """(mean (size, C) of the rows of ``values`` (M, C) by ``index`` (M,), count (size,)): ``index_add_``
    sums divided by the counts (empty cells: 0). Hand-written in three lines instead of depending on
    torch_scatter (sdist only, a 6-minute build; equal results, SENSORS_AND_PROTOCOLS.md §1); rows, not
    columns, because a row-wise ``index_add_`` is the fast one on the CPU."""
    sums = values.new_zeros(size, values.shape[1]).index_add_(0, index, values)
    count = values.new_zeros(size).index_add_(0, index, torch.ones_like(index, dtype=values.dtype))
    return sums / count.clamp(min=1.0)[:, None], count


def point_features(points: Tensor, index: Tensor, pillars: Pillars, size: int) -> Tensor:
    """The 15 per-point features (M, 15) of M valid points (M, 5) in flat cells ``index`` (M,) of ``size``:
    the 5 channels, the pillar's point count, xyz − centroid, centroid, xyz − pillar centre."""
    xyz = points[:, :3]
    centroids, count = scatter_mean(xyz, index, size)
    centroid = centroids[index]
    centre = pillars.centres(index % pillars.cells)
    return torch.cat([points, count[index, None], xyz - centroid, centroid, xyz - centre], dim=1)


class ReferenceTrunk(nn.Module):
    """P-MapNet's 2-D trunk (width ``w``; 64 in the reference): block1 w×2 s1, block2 2w×3 s2, block3
    4w×3 s2; up1 conv, up2 ×2 upsample + conv, up3 ×4 upsample + conv (bilinear, corners aligned; sized
    to the grid, so H and W need not be multiples of 4); concat 7w → 3×3 4w → 3×3 2w → 1×1 C."""

    def __init__(self, w: int, channels: int, shape: tuple[int, int]) -> None:
        super().__init__()
        self.block1 = PillarBlock(w, w, 2, 1)
        self.block2 = PillarBlock(w, 2 * w, 3, 2)
        self.block3 = PillarBlock(2 * w, 4 * w, 3, 2)
        self.up1 = nn.Sequential(*_conv_bn_relu(w, w))
        self.up2 = nn.Sequential(
            nn.Upsample(size=shape, mode="bilinear", align_corners=True), *_conv_bn_relu(2 * w, 2 * w)
        )
        self.up3 = nn.Sequential(
            nn.Upsample(size=shape, mode="bilinear", align_corners=True), *_conv_bn_relu(4 * w, 4 * w)
        )
        self.conv_out = nn.Sequential(
            *_conv_bn_relu(7 * w, 4 * w), *_conv_bn_relu(4 * w, 2 * w), nn.Conv2d(2 * w, channels, 1)
        )

    def forward(self, x: Tensor) -> Tensor:
        f1 = self.block1(x)
        f2 = self.block2(f1)
        f3 = self.block3(f2)
        return self.conv_out(torch.cat([self.up1(f1), self.up2(f2), self.up3(f3)], dim=1))


class FastTrunk(nn.Module):
    """The ``fast`` trunk, from the profile of the reference at 200 x 400 (~190 GMAC a forward, ~85 % of it
    in the full-resolution convolutions after the upsampling: 4w and 2w channels convolved there, then
    7w → 4w → 2w): here each up-branch is a 1×1 conv to w channels at its own resolution *before* the
    upsampling, block 1 has one full-resolution conv instead of two, blocks 2 and 3 two convs instead of
    three, and the head is 3×3 3w → w + 1×1 w → C (~21 GMAC). Same input (B, w, H, W) and output."""

    def __init__(self, w: int, channels: int, shape: tuple[int, int]) -> None:
        super().__init__()
        self.shape = shape
        self.block1 = PillarBlock(w, w, 1, 1)
        self.block2 = PillarBlock(w, 2 * w, 2, 2)
        self.block3 = PillarBlock(2 * w, 4 * w, 2, 2)
        self.lat2 = nn.Sequential(*_conv_bn_relu(2 * w, w, kernel=1))
        self.lat3 = nn.Sequential(*_conv_bn_relu(4 * w, w, kernel=1))
        self.conv_out = nn.Sequential(*_conv_bn_relu(3 * w, w), nn.Conv2d(w, channels, 1))

    def forward(self, x: Tensor) -> Tensor:
        f1 = self.block1(x)
        f2 = self.block2(f1)
        f3 = self.block3(f2)
        up2 = F.interpolate(self.lat2(f2), size=self.shape, mode="bilinear", align_corners=True)
        up3 = F.interpolate(self.lat3(f3), size=self.shape, mode="bilinear", align_corners=True)
        return self.conv_out(torch.cat([f1, up2, up3], dim=1))


TRUNKS: dict[str, type[nn.Module]] = {"reference": ReferenceTrunk, "fast": FastTrunk}


class PointPillarsBEV(BEVSource):
    """PointPillars (``bev_source = "lidar"``): points (B, N, 5) + mask → BEV map (B, C, H, W) on ``grid``
    (see the module docstring). ``width``: PointNet and first-stage width w (64: P-MapNet);
    ``z_range``: the one z cell (metres, ego frame; P-MapNet: −10 to 10)."""

    requires: ClassVar[tuple[str, ...]] = ("points",)

    def __init__(
        self,
        channels: int,
        grid: EgoGrid,
        variant: str = "reference",
        width: int = 64,
        z_range: tuple[float, float] = (-10.0, 10.0),
    ) -> None:
        super().__init__(channels=channels, grid=grid)
        if variant not in TRUNKS:
            raise ValueError(f"unknown PointPillars variant {variant!r}; use one of {', '.join(TRUNKS)}")
        self.variant = variant
        self.width = int(width)
        self.pillars = Pillars(grid, z_range)
        self.pn = PointNet(POINT_FEATURES, self.width)
        self.trunk = TRUNKS[variant](self.width, channels, grid.shape)

    @classmethod
    def from_config(cls, cfg: ModelConfig, grid: EgoGrid) -> PointPillarsBEV:
        """``cfg.lidar`` (variant: ``cfg.lidar.variant``, else ``cfg.variant``) with C = ``cfg.bev_channels``."""
        return cls.from_lidar_config(cfg.lidar, cfg.bev_channels, grid, cfg.variant)

    @classmethod
    def from_lidar_config(cls, lidar: LidarConfig, channels: int, grid: EgoGrid, variant: str) -> PointPillarsBEV:
        return cls(channels, grid, lidar.variant or variant, lidar.width, lidar.z_range_m)

    def pool(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        """Pillar features (B, w, H, W): the PointNet's output averaged over each pillar's valid points."""
        if points.dim() != 3 or points.shape[-1] != POINT_CHANNELS:
            raise DataError(
                f"batch['points'] must be (B, N, {POINT_CHANNELS}) (x, y, z, intensity, dt); got {tuple(points.shape)}"
            )
        if mask is not None and tuple(mask.shape) != tuple(points.shape[:2]):
            raise DataError(f"batch['points_mask'] must be (B, N) = {tuple(points.shape[:2])}; got {tuple(mask.shape)}")
        b = points.shape[0]
        points = points.to(torch.float32)
        index, valid = self.pillars.assign(points, mask)
        size = b * self.pillars.cells
        flat = (index + torch.arange(b, device=points.device)[:, None] * self.pillars.cells)[valid]
        chosen = points[valid]
        features = point_features(chosen, flat, self.pillars, size)
        if chosen.shape[0] > 1 or (chosen.shape[0] == 1 and not self.training):
            encoded = self.pn(features)
        else:  # < 2 valid points in a training batch: batch norm has no statistics; the pillars stay empty
            encoded = features.new_zeros(0, self.width) + 0.0 * sum(p.sum() for p in self.pn.parameters())
        pooled, _ = scatter_mean(encoded, flat, size)
        h, w = self.grid.shape
        # (B·H·W, w) rows are the channels-last layout of (B, w, H, W): a view, no copy
        return pooled.view(b, h, w, self.width).permute(0, 3, 1, 2)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        if "points" not in batch:
            raise DataError(
                "bev_source 'lidar' needs batch['points'] (B, N, 5); build the cache with 'sdprior cache ... --lidar'"
            )
        x = self.pool(batch["points"], batch.get("points_mask"))
        if self.variant == "reference":
            x = x.contiguous()
        return self.trunk(x)
