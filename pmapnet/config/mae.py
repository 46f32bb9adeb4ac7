"""The HD-map prior's configuration: :class:`MAEConfig` (``[mae]``: the masked autoencoder, P-MapNet's
``vit_base_patch8`` head by default) with its nested :class:`MaskConfig` (``[mae.mask]``: the
pre-training masking); presets :data:`MAE_CPU_SMALL`, :data:`MAE_TINY`. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from sdprior.classes import N_CLASSES

from . import fields as f
from .model import DEFAULT_INSTANCE_DIM, DEFAULT_N_DIRECTION, VARIANTS

#: masking of the pre-training input (see :mod:`pmapnet.models.hd_prior.masking`)
MASK_MODES: tuple[str, ...] = ("random", "grid", "none")


def _unit_range(table: object, name: str) -> tuple[float, float]:
    """A (low, high) pair of numbers with 0 <= low <= high <= 1 (a list from TOML is accepted)."""
    value = getattr(table, name)
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)) or len(value) != 2:
        raise f.fail(table, name, f"must be two numbers [low, high] in [0, 1]; got {value!r}")
    low, high = (f.float_in(table, name, 0.0, 1.0, value=v) for v in value)
    if low > high:
        raise f.fail(table, name, f"must be [low, high] with low <= high; got {value!r}")
    return low, high


@dataclass(frozen=True)
class MaskConfig(f.Table):
    """How the 4-channel GT map is masked for MAE pre-training (see :mod:`pmapnet.models.hd_prior.masking`).

    - ``mode``: one of :data:`MASK_MODES`. ``random``: per sample an n × n patch grid, n drawn from
      ``grid_counts`` (P-MapNet's code: 25, 20, 10, 8 = 8×16 … 25×50 px patches at 200 × 400), the
      divider + ped_crossing group and the boundary channel each masking their own patches;
      ``grid``: the checkerboard of a ``grid_count`` × ``grid_count`` grid (every other patch, ratio 0.5);
      ``none``: nothing masked.
    - ``ratio``: ``None`` (P-MapNet's 120 m config, ``mask_ratio = -1``): per sample, the divider + ped
      ratio is drawn from U(``ratio_range``) and the boundary ratio from U(``boundary_ratio_range``);
      a number in [0, 1] fixes both (the reference's 60 / 240 m configs: 0.5). ``random`` mode only:
      a ratio with another mode is refused.
    - ``seed``: seeds the draws together with the sample index and the epoch.
    """

    TABLE: ClassVar[str] = "mae.mask"

    mode: str = "random"
    ratio: float | None = None
    ratio_range: tuple[float, float] = (0.0, 0.7)
    boundary_ratio_range: tuple[float, float] = (0.0, 0.5)
    grid_counts: tuple[int, ...] = (25, 20, 10, 8)
    grid_count: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        f.choice(self, "mode", MASK_MODES)
        if self.ratio is not None:
            f.setfield(self, "ratio", f.float_in(self, "ratio", 0.0, 1.0))
            if self.mode != "random":
                raise f.fail(
                    self,
                    "ratio",
                    f"= {self.ratio:g} is set but mae.mask.mode is {self.mode!r}: a fixed ratio applies to the "
                    "random mask only (grid masks half the patches, none masks nothing)",
                )
        f.setfield(self, "ratio_range", _unit_range(self, "ratio_range"))
        f.setfield(self, "boundary_ratio_range", _unit_range(self, "boundary_ratio_range"))
        counts = self.grid_counts
        if isinstance(counts, (str, bytes)) or not isinstance(counts, (tuple, list)) or not counts:
            raise f.fail(self, "grid_counts", f"must be a non-empty list of integers >= 1; got {counts!r}")
        for n in counts:
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise f.fail(self, "grid_counts", f"must be a non-empty list of integers >= 1; got {counts!r}")
        f.setfield(self, "grid_counts", tuple(int(n) for n in counts))
        f.int_at_least(self, "grid_count", 2)
        f.int_at_least(self, "seed", 0)


@dataclass(frozen=True)
class MAEConfig(f.Table):
    """The HD-map prior: a ViT masked autoencoder over the 4-channel map raster
    (:class:`~pmapnet.models.hd_prior.mae.MapMAE`).

    Defaults are P-MapNet's ``vit_base_patch8`` head (MODEL_REFERENCE.md, "HD prior"): ``patch`` 8,
    ``vit_dim`` 768 (the token width D), ``depth`` 12, ``heads`` 12, ``mlp_ratio`` 4, ``qkv_bias``;
    ``dropout`` on the position embedding, the attention output projection and the MLP (timm's
    ``drop_rate``; 0 in the reference). ``decoder_width`` / ``decoder_blocks``: the BEV decoder (as
    :class:`~pmapnet.config.ModelConfig`); ``variant``: ``reference`` (P-MapNet's structure) or ``fast``
    (cheaper upsampling and decoder); ``instance_dim`` / ``n_direction`` / ``n_classes``: the heads (16,
    37, 3); ``mask``: the pre-training masking (:class:`MaskConfig`). Before 0.3 ``vit_dim`` was called
    ``embed_dim`` and ``instance_dim`` ``embed_out``; both old names are still read.
    """

    TABLE: ClassVar[str] = "mae"
    RENAMED: ClassVar[dict[str, str]] = {"embed_dim": "vit_dim", "embed_out": "instance_dim"}

    patch: int = 8
    vit_dim: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    dropout: float = 0.0
    decoder_width: int = 64
    decoder_blocks: int = 2
    variant: str = "reference"
    instance_dim: int = DEFAULT_INSTANCE_DIM
    n_direction: int = DEFAULT_N_DIRECTION
    n_classes: int = N_CLASSES
    mask: MaskConfig = field(default_factory=MaskConfig)

    def __post_init__(self) -> None:
        for name in ("patch", "vit_dim", "heads", "decoder_width", "decoder_blocks", "instance_dim", "n_direction"):
            f.int_at_least(self, name, 1)
        f.int_at_least(self, "n_classes", 1)
        f.int_at_least(self, "depth", 0)
        if self.vit_dim % self.heads:
            raise f.fail(self, "vit_dim", f"({self.vit_dim}) must be a multiple of mae.heads ({self.heads})")
        f.float_in(self, "mlp_ratio", 1e-6)
        f.float_in(self, "dropout", 0.0, 1.0, high_open=True)
        f.boolean(self, "qkv_bias")
        f.choice(self, "variant", VARIANTS)
        f.nested(self, "mask", MaskConfig)

    @property
    def seg_channels(self) -> int:
        """Input and segmentation-head channels: background + the HD classes."""
        return self.n_classes + 1


#: a tiny MAE for unit tests (32 × 64 canvases, patch 8: 32 tokens)
MAE_TINY = MAEConfig(vit_dim=32, depth=1, heads=2, mlp_ratio=2.0, decoder_width=8, decoder_blocks=1, variant="fast")
#: a CPU-sized MAE at 120 × 60 m @0.3 m (configs/cpu-small.toml), fast variant
MAE_CPU_SMALL = MAEConfig(vit_dim=64, depth=2, heads=4, decoder_width=16, variant="fast")
