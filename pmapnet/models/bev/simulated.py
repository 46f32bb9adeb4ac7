"""``observed``: a SIMULATION of onboard perception built from the ground truth, lifted to C channels
by a small conv stem (:class:`SimulatedObservation`).

Every random choice of the simulation is a counter-based hash (:mod:`pmapnet.models.hashing`) of
(``seed``, ``batch["index"]``, epoch, what is drawn), so a sample's observation depends only on those: not
on the batch it is in, the device, the number of processes or the random state.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sdprior.classes import N_CLASSES
from sdprior.grid import EgoGrid

from ...config import ModelConfig, ObservedConfig
from ...errors import DataError
from ..hashing import Stream, uniform
from .base import BEVSource, sample_index

#: instance ids are hashed modulo this table size (ids above it share a draw; a patch holds far fewer)
INSTANCE_TABLE = 1024


def _gaussian_kernel(sigma_px: float) -> Tensor:
    radius = max(1, math.ceil(3 * sigma_px))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma_px) ** 2)
    return k / k.sum()


class SimulatedObservation(BEVSource):
    """SIMULATED onboard perception from the ground truth (``bev_source = "observed"``), then a conv stem.

    This is a simulation, not a perception model: it degrades the GT class raster ``batch["gt"]``
    (B, 3, H, W) the way a perception system's output is imperfect, in this order:

    1. **missed instances**: each GT instance (``batch["instances"]`` (B, 3, H, W) ids, one polyline of one
       class) is dropped whole with probability ``instance_dropout``. Without ``instances`` the GT is cut
       into ``cell_m`` × ``cell_m`` cells and each (cell, class) is dropped with that probability instead
       (pieces of lines vanish, not whole lines; connected components are not computed: too costly to
       vectorise).
    2. **false positives**: each ``fp_cell_m`` (lateral) × 4·``fp_cell_m`` (forward) cell of each class is lit
       with probability ``false_positive_rate`` (spurious short marks along the driving direction).
    3. **blur**: a Gaussian of sigma ``blur_px`` pixels (soft, uncertain edges; values stay in [0, 1]).
    4. **limited field of view**: everything outside ``-range_behind_m <= x_ego <= range_ahead_m`` (and
       ``|y_ego| <= range_lateral_m`` when set) is zeroed, AFTER the blur, so nothing at all is visible
       beyond the sensor range;
    5. **occlusion**: ``occluders`` axis-aligned rectangles per sample (sides uniform in
       [``occluder_min_m``, ``occluder_max_m``], centres uniform in the visible range) are zeroed too.

    Output: the observed class raster (B, 3, H, W) in [0, 1] plus, with ``visibility_channel``, the
    visibility mask (1 = seen) as a 4th channel; :meth:`lift` (a 3×3 conv + BN + ReLU + 1×1 conv stem)
    turns it into the (B, C, H, W) BEV map.

    NOT simulated: camera/LiDAR geometry (no frustum or ray casting; occluders are not cast by objects and
    do not shadow what lies behind them), depth or range-dependent error (quality does not fall with
    distance), localisation/calibration error (no shift or rotation of the observation), class confusion
    (a missed line never turns into another class), weather/lighting, and temporal consistency (each
    sample is drawn independently; consecutive frames of a log do not see the same occluders).

    Determinism: every draw is a counter-based hash of (``seed``, ``batch["index"]``, epoch, stream, class,
    instance id or cell), so the same sample in the same epoch gets the same observation whatever batch,
    device or process it is in; a new epoch (:meth:`set_epoch`) gives a new one. Vectorised over the batch
    and the pixels; no ``.item()`` (``torch.compile``-friendly: the epoch is a buffer, not a Python int).
    """

    requires: ClassVar[tuple[str, ...]] = ("gt",)

    epoch: Tensor
    col_x: Tensor
    row_y: Tensor
    in_range: Tensor
    cell_row: Tensor
    cell_col: Tensor
    fp_row: Tensor
    fp_col: Tensor

    def __init__(self, cfg: ObservedConfig, grid: EgoGrid, channels: int, seed: int = 0) -> None:
        super().__init__(channels=channels, grid=grid)
        self.cfg = cfg
        self.seed = int(seed)
        self.shape = grid.shape
        res = grid.resolution
        col_x = torch.as_tensor(grid.column_x(), dtype=torch.float32)
        row_y = torch.as_tensor(grid.row_y(), dtype=torch.float32)
        visible_x = (col_x >= -cfg.range_behind_m) & (col_x <= cfg.range_ahead_m)
        visible_y = (row_y.abs() <= cfg.range_lateral_m) if cfg.range_lateral_m > 0 else torch.ones_like(row_y) > 0
        self.register_buffer("col_x", col_x, persistent=False)
        self.register_buffer("row_y", row_y, persistent=False)
        self.register_buffer("in_range", (visible_y[:, None] & visible_x[None, :]).float(), persistent=False)
        self.register_buffer("epoch", torch.zeros((), dtype=torch.int64), persistent=False)
        h, w = grid.shape
        cell = max(1, round(cfg.cell_m / res))
        fp_y, fp_x = max(1, round(cfg.fp_cell_m / res)), max(1, round(4 * cfg.fp_cell_m / res))
        self.register_buffer("cell_row", torch.arange(h) // cell, persistent=False)
        self.register_buffer("cell_col", torch.arange(w) // cell, persistent=False)
        self.register_buffer("fp_row", torch.arange(h) // fp_y, persistent=False)
        self.register_buffer("fp_col", torch.arange(w) // fp_x, persistent=False)
        self.n_cells = (-(-h // cell), -(-w // cell))
        self.n_fp_cells = (-(-h // fp_y), -(-w // fp_x))
        # occluder centres are drawn inside the visible box
        x_lo, x_hi = max(-cfg.range_behind_m, -grid.range_x / 2), min(cfg.range_ahead_m, grid.range_x / 2)
        y_half = cfg.range_lateral_m if cfg.range_lateral_m > 0 else grid.range_y / 2
        self.occluder_box = (x_lo, x_hi, -min(y_half, grid.range_y / 2), min(y_half, grid.range_y / 2))
        self.blur: Tensor | None
        if cfg.blur_px > 0:
            self.register_buffer("blur", _gaussian_kernel(cfg.blur_px), persistent=False)
        else:
            self.blur = None
        n_in = cfg.n_channels
        self.stem = nn.Sequential(
            nn.Conv2d(n_in, cfg.stem_channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cfg.stem_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.stem_channels, channels, 1),
        )

    @classmethod
    def from_config(cls, cfg: ModelConfig, grid: EgoGrid) -> SimulatedObservation:
        """The simulation of ``cfg.observed``, seeded by ``cfg.seed``, lifted to ``cfg.bev_channels``."""
        return cls(cfg.observed, grid, cfg.bev_channels, cfg.seed)

    def set_epoch(self, epoch: int) -> None:
        self.epoch.fill_(int(epoch))

    # -- the simulation --------------------------------------------------------------------------------
    def _keep(self, batch: dict[str, Tensor], idx: Tensor, gt: Tensor) -> Tensor:
        """(B, 3, H, W) 1 where the GT is kept (not a missed instance / cell)."""
        b, c, h, w = gt.shape
        p = self.cfg.instance_dropout
        cls = torch.arange(c, device=gt.device)
        if "instances" in batch:
            ids = torch.arange(INSTANCE_TABLE, device=gt.device)
            draw = uniform(self.seed, Stream.INSTANCE, idx[:, None, None], self.epoch, cls[None, :, None], ids)
            keep = (draw >= p) | (ids == 0)  # id 0: no instance
            inst = batch["instances"].to(torch.int64).remainder(INSTANCE_TABLE).reshape(b, c, h * w)
            return torch.gather(keep.to(gt.dtype), 2, inst).reshape(b, c, h, w)
        hc, wc = self.n_cells
        rows = torch.arange(hc, device=gt.device)[:, None]
        cols = torch.arange(wc, device=gt.device)[None, :]
        draw = uniform(
            self.seed, Stream.CELL, idx[:, None, None, None], self.epoch, cls[None, :, None, None], rows, cols
        )
        keep = (draw >= p).to(gt.dtype)
        return keep[:, :, self.cell_row][:, :, :, self.cell_col]

    def _false_positives(self, idx: Tensor, gt: Tensor) -> Tensor:
        c = gt.shape[1]
        hf, wf = self.n_fp_cells
        cls = torch.arange(c, device=gt.device)[None, :, None, None]
        rows = torch.arange(hf, device=gt.device)[:, None]
        cols = torch.arange(wf, device=gt.device)[None, :]
        draw = uniform(self.seed, Stream.FALSE_POSITIVE, idx[:, None, None, None], self.epoch, cls, rows, cols)
        lit = (draw < self.cfg.false_positive_rate).to(gt.dtype)
        return lit[:, :, self.fp_row][:, :, :, self.fp_col]

    def _occluded(self, idx: Tensor, dtype: torch.dtype) -> Tensor:
        """(B, 1, H, W) 1 where an occluder hides the ground."""
        k = self.cfg.occluders
        b = idx.shape[0]
        if k == 0:
            return torch.zeros(b, 1, *self.shape, dtype=dtype, device=idx.device)
        blocks = torch.arange(k, device=idx.device)[None, :, None]
        what = torch.arange(4, device=idx.device)[None, None, :]
        u = uniform(self.seed, Stream.OCCLUDER, idx[:, None, None], self.epoch, blocks, what)  # (B, K, 4)
        x_lo, x_hi, y_lo, y_hi = self.occluder_box
        lo, hi = self.cfg.occluder_min_m, self.cfg.occluder_max_m
        cx = x_lo + (x_hi - x_lo) * u[..., 0]
        cy = y_lo + (y_hi - y_lo) * u[..., 1]
        half_x = 0.5 * (lo + (hi - lo) * u[..., 2])
        half_y = 0.5 * (lo + (hi - lo) * u[..., 3])
        in_x = (self.col_x[None, None, :] - cx[..., None]).abs() <= half_x[..., None]  # (B, K, W)
        in_y = (self.row_y[None, None, :] - cy[..., None]).abs() <= half_y[..., None]  # (B, K, H)
        return (in_y[..., :, None] & in_x[..., None, :]).any(dim=1, keepdim=True).to(dtype)

    def _blur(self, x: Tensor) -> Tensor:
        if self.blur is None:
            return x
        c = x.shape[1]
        k = self.blur.to(x.dtype)
        r = (k.numel() - 1) // 2
        x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, r), groups=c)
        return F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(r, 0), groups=c)

    def simulate(self, batch: dict[str, Tensor]) -> Tensor:
        """The SIMULATED observation (B, 3 [+ 1 visibility], H, W) float32 in [0, 1] (see the class doc)."""
        if "gt" not in batch:
            raise DataError("bev_source 'observed' (a simulation from the ground truth) needs batch['gt']")
        gt = batch["gt"].to(torch.float32)
        if tuple(gt.shape[-2:]) != tuple(self.shape) or gt.shape[1] != N_CLASSES:
            raise DataError(
                f"batch['gt'] must be (B, {N_CLASSES}, {self.shape[0]}, {self.shape[1]}); got {tuple(gt.shape)}"
            )
        idx = sample_index(batch)
        seen = gt * self._keep(batch, idx, gt)
        seen = torch.maximum(seen, self._false_positives(idx, gt))
        seen = self._blur(seen).clamp_(0.0, 1.0)
        visible = self.in_range * (1.0 - self._occluded(idx, gt.dtype))  # (B, 1, H, W)
        seen = seen * visible
        if self.cfg.visibility_channel:
            seen = torch.cat([seen, visible], dim=1)
        return seen

    def lift(self, observation: Tensor) -> Tensor:
        """The conv stem: observation (B, 3|4, H, W) → BEV map (B, C, H, W)."""
        return self.stem(observation)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return self.lift(self.simulate(batch))

    def forward_with_extras(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """(the BEV map, ``{"observation": the simulated class raster (B, 3|4, H, W)}``)."""
        observation = self.simulate(batch)
        return self.lift(observation), {"observation": observation}
