"""Model configuration: :class:`ModelConfig` (the post-BEV model and its BEV source) and
:class:`ObservedConfig` (the parameters of the simulated onboard perception of the ``observed`` source).

Both are frozen dataclasses with ``to_dict`` / ``from_dict`` (JSON/TOML-ready; unknown keys raise a
``ValueError`` naming them). Bad values raise :class:`sdprior.errors.ConfigError` (a ``ValueError``) naming
the field. Defaults give P-MapNet's SD-prior model (``PMapNet_SD``, C+L input: C = 192) at its reference
sizes; :data:`CPU_SMALL` and :data:`TINY` are smaller presets.

The HD prior (issue 10): :class:`MAEConfig` (the masked autoencoder, P-MapNet's ``vit_base_patch8`` head by
default; presets :data:`MAE_CPU_SMALL`, :data:`MAE_TINY`) with its nested :class:`MaskConfig` (the
pre-training masking); their errors name ``mae.<field>`` / ``mask.<field>``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from sdprior.classes import N_CLASSES
from sdprior.errors import ConfigError
from sdprior.settings import N_DIRECTION_CLASSES

#: SD fusion modes (the paper's ablation): no SD input, raster concatenation, SD-CNN-feature
#: concatenation, cross-attention of BEV queries to SD tokens (P-MapNet)
FUSION_MODES: tuple[str, ...] = ("none", "concat", "cnn-concat", "cross-attn")
#: model variants: P-MapNet's structure, or the faster one with the same inputs and outputs
VARIANTS: tuple[str, ...] = ("reference", "fast")
#: BEV sources (see :mod:`pmapnet.models.bev`)
BEV_SOURCES: tuple[str, ...] = ("cached", "sd-only", "observed")
#: instance embedding size and direction classes (36 bins of 10 degrees + "none") of P-MapNet's heads
DEFAULT_EMBED_DIM = 16
DEFAULT_N_DIRECTION = N_DIRECTION_CLASSES + 1


def _unknown_keys(cls: type, data: Mapping[str, Any]) -> None:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(
            f"{cls.__name__}: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(names))}"
        )


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}; got {value!r}")


def _check_float(name: str, value: object, low: float, high: float = math.inf, high_open: bool = False) -> None:
    ok = False
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(float(value)):
        ok = low <= float(value) and (float(value) < high if high_open else float(value) <= high)
    if not ok:
        bound = f"in [{low:g}, {high:g}{')' if high_open else ']'}" if math.isfinite(high) else f">= {low:g}"
        raise ConfigError(f"{name} must be a number {bound}; got {value!r}")


def _check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name}: unknown value {value!r}; use one of: {', '.join(choices)}")


@dataclass(frozen=True)
class ObservedConfig:
    """Parameters of the SIMULATED onboard perception (``bev_source = "observed"``), metres / pixels.

    See :class:`pmapnet.models.bev.SimulatedObservation` for what is simulated and what is not.

    - ``range_ahead_m`` / ``range_behind_m``: visible where ``-range_behind_m <= x_ego <= range_ahead_m``
      (P-MapNet's question: what lies beyond the sensors); ``range_lateral_m``: ``|y_ego|`` limit, 0 = none.
    - ``instance_dropout``: probability that a whole GT instance (a polyline of one class) is missed
      (with ``batch["instances"]``; without it, ``cell_m``-sized cells of GT are dropped instead).
    - ``occluders``: random axis-aligned occlusion blocks per sample, sides uniform in
      [``occluder_min_m``, ``occluder_max_m``], placed inside the visible range.
    - ``blur_px``: Gaussian blur sigma (pixels) of the observed class raster (0 = none).
    - ``false_positive_rate``: probability that a ``fp_cell_m`` (lateral) × 4·``fp_cell_m`` (forward) cell of
      the visible area is lit, per class (spurious short marks along the driving direction).
    - ``visibility_channel``: append the visibility mask as a 4th channel (the sensor knows what it saw).
    - ``stem_channels``: width of the small conv stem lifting the 3/4-channel raster to C channels.
    """

    range_ahead_m: float = 30.0
    range_behind_m: float = 30.0
    range_lateral_m: float = 0.0
    instance_dropout: float = 0.15
    cell_m: float = 6.0
    occluders: int = 3
    occluder_min_m: float = 2.0
    occluder_max_m: float = 8.0
    blur_px: float = 1.0
    false_positive_rate: float = 0.01
    fp_cell_m: float = 1.5
    visibility_channel: bool = True
    stem_channels: int = 32

    def __post_init__(self) -> None:
        for name in ("range_ahead_m", "range_behind_m", "range_lateral_m", "blur_px"):
            _check_float(f"observed.{name}", getattr(self, name), 0.0)
        for name in ("cell_m", "occluder_min_m", "fp_cell_m"):
            _check_float(f"observed.{name}", getattr(self, name), 1e-6)
        _check_float("observed.occluder_max_m", self.occluder_max_m, float(self.occluder_min_m))
        _check_float("observed.instance_dropout", self.instance_dropout, 0.0, 1.0)
        _check_float("observed.false_positive_rate", self.false_positive_rate, 0.0, 1.0)
        _check_int("observed.occluders", self.occluders, 0)
        _check_int("observed.stem_channels", self.stem_channels, 1)
        if not isinstance(self.visibility_channel, bool):
            raise ConfigError(f"observed.visibility_channel must be true or false; got {self.visibility_channel!r}")

    @property
    def n_channels(self) -> int:
        """Channels of the observed raster: the HD classes (+ visibility)."""
        return N_CLASSES + int(self.visibility_channel)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ObservedConfig:
        _unknown_keys(cls, data)
        return cls(**dict(data))


@dataclass(frozen=True)
class ModelConfig:
    """The model: BEV source → SD fusion → BEV decoder with three heads (seg 4, embedding 16, direction 37).

    - ``bev_channels`` C of the BEV map (P-MapNet C+L: 192, camera only: 64); ``sd_channels`` C_sd >= 1.
    - ``fusion``: one of :data:`FUSION_MODES`; ``variant``: ``reference`` (P-MapNet's structure and size)
      or ``fast`` (same inputs/outputs, see :mod:`pmapnet.models.pmapnet`); ``bev_source``: one of
      :data:`BEV_SOURCES`.
    - attention: ``d_model`` 64, ``heads`` 8, ``ffn`` 192, ``layers`` 2, ``dropout`` 0.1 (P-MapNet's code);
      ``attn_dropout``: dropout of the attention probabilities; ``None`` = ``dropout`` for the reference
      variant (P-MapNet), 0 for the fast one (on the CPU it forces PyTorch's slow math attention kernel);
      ``downsample`` 8: BEV → token grid factor (log2(downsample) stride-2 convs; a power of two).
    - ``sd_hidden``: first width of the SD conv encoder (P-MapNet: 32, then ``d_model``).
    - ``decoder_width`` w: ResNet-18-style decoder widths w, 2w, 4w (P-MapNet: 64 → 64/128/256, heads
      4w → 2w); ``decoder_blocks``: residual blocks per stage (ResNet-18: 2).
    - ``sd_dropout``: training only, the fraction of samples whose SD input is zeroed (seeded by
      ``seed``, the sample index and the epoch). ``seed`` also seeds the observed simulation.
    """

    bev_channels: int = 192
    sd_channels: int = 1
    fusion: str = "cross-attn"
    variant: str = "reference"
    bev_source: str = "observed"
    d_model: int = 64
    heads: int = 8
    ffn: int = 192
    layers: int = 2
    dropout: float = 0.1
    attn_dropout: float | None = None
    embed_dim: int = DEFAULT_EMBED_DIM
    n_direction: int = DEFAULT_N_DIRECTION
    n_classes: int = N_CLASSES
    downsample: int = 8
    sd_hidden: int = 32
    decoder_width: int = 64
    decoder_blocks: int = 2
    sd_dropout: float = 0.0
    seed: int = 0
    observed: ObservedConfig = field(default_factory=ObservedConfig)

    def __post_init__(self) -> None:
        for name in (
            "bev_channels",
            "sd_channels",
            "d_model",
            "heads",
            "ffn",
            "embed_dim",
            "n_direction",
            "n_classes",
            "sd_hidden",
            "decoder_width",
            "decoder_blocks",
        ):
            _check_int(name, getattr(self, name), 1)
        _check_int("layers", self.layers, 0)
        _check_int("seed", self.seed, 0)
        _check_int("downsample", self.downsample, 2)
        if self.downsample & (self.downsample - 1):
            raise ConfigError(f"downsample must be a power of two (2, 4, 8, 16...); got {self.downsample!r}")
        if self.d_model % 2:
            raise ConfigError(f"d_model must be even (sine position embedding: d_model/2 per axis); got {self.d_model}")
        if self.d_model % self.heads:
            raise ConfigError(f"d_model ({self.d_model}) must be a multiple of heads ({self.heads})")
        _check_float("dropout", self.dropout, 0.0, 1.0, high_open=True)
        if self.attn_dropout is not None:
            _check_float("attn_dropout", self.attn_dropout, 0.0, 1.0, high_open=True)
        _check_float("sd_dropout", self.sd_dropout, 0.0, 1.0)
        _check_choice("fusion", self.fusion, FUSION_MODES)
        _check_choice("variant", self.variant, VARIANTS)
        _check_choice("bev_source", self.bev_source, BEV_SOURCES)
        if isinstance(self.observed, Mapping):
            object.__setattr__(self, "observed", ObservedConfig.from_dict(self.observed))
        if not isinstance(self.observed, ObservedConfig):
            raise ConfigError(f"observed must be an ObservedConfig or a mapping; got {type(self.observed).__name__}")

    @property
    def seg_channels(self) -> int:
        """Segmentation head channels: background + the HD classes."""
        return self.n_classes + 1

    @property
    def uses_sd(self) -> bool:
        """Whether the SD raster enters the model."""
        return self.fusion != "none"

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with ``changes`` (validated); ``observed`` may be a mapping of its fields to change."""
        if isinstance(changes.get("observed"), Mapping):
            changes["observed"] = dataclasses.replace(self.observed, **changes["observed"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (nested ``observed``), JSON/TOML-ready (``attn_dropout`` omitted while ``None``)."""
        data = dataclasses.asdict(self)
        if data["attn_dropout"] is None:
            del data["attn_dropout"]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys raise ``ValueError``."""
        _unknown_keys(cls, data)
        values = dict(data)
        if "observed" in values:
            observed = values["observed"]
            values["observed"] = ObservedConfig.from_dict(observed) if isinstance(observed, Mapping) else observed
        return cls(**values)


#: a CPU-sized model at 120 x 60 m @0.3 m (configs/cpu-small.toml): 760,193 post-BEV parameters; a training
#: step at batch 4 takes ~1.6 s on 2 quiet threads (cross-attn, "observed" source, loss and Adam included)
CPU_SMALL = ModelConfig(
    bev_channels=32, variant="fast", d_model=64, heads=8, ffn=128, layers=2, sd_hidden=16, decoder_width=24
)
#: a tiny model for unit tests (32 x 64 canvases)
TINY = ModelConfig(
    bev_channels=8,
    variant="fast",
    d_model=16,
    heads=2,
    ffn=32,
    layers=1,
    sd_hidden=8,
    decoder_width=8,
    decoder_blocks=1,
    observed=ObservedConfig(stem_channels=8),
)


# -- the HD-map prior (masked autoencoder, issue 10) ------------------------------------------------------

#: masking of the pre-training input (see :mod:`pmapnet.models.masking`)
MASK_MODES: tuple[str, ...] = ("random", "grid", "none")


def _check_range(name: str, value: object) -> tuple[float, float]:
    """A (low, high) pair of numbers with 0 <= low <= high <= 1 (a list from TOML is accepted)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ConfigError(f"{name} must be two numbers [low, high] in [0, 1]; got {value!r}")
    for v in value:
        _check_float(name, v, 0.0, 1.0)
    low, high = float(value[0]), float(value[1])
    if low > high:
        raise ConfigError(f"{name} must be [low, high] with low <= high; got {value!r}")
    return low, high


@dataclass(frozen=True)
class MaskConfig:
    """How the 4-channel GT map is masked for MAE pre-training (see :mod:`pmapnet.models.masking`).

    - ``mode``: one of :data:`MASK_MODES`. ``random``: per sample an n × n patch grid, n drawn from
      ``grid_counts`` (P-MapNet's code: 25, 20, 10, 8 = 8×16 … 25×50 px patches at 200 × 400), the
      divider + ped_crossing group and the boundary channel each masking their own patches;
      ``grid``: the checkerboard of a ``grid_count`` × ``grid_count`` grid (every other patch, ratio 0.5);
      ``none``: nothing masked.
    - ``ratio``: ``None`` (P-MapNet's 120 m config, ``mask_ratio = -1``): per sample, the divider + ped
      ratio is drawn from U(``ratio_range``) and the boundary ratio from U(``boundary_ratio_range``);
      a number in [0, 1] fixes both (the reference's 60 / 240 m configs: 0.5). ``random`` mode only.
    - ``seed``: seeds the draws together with the sample index and the epoch.
    """

    mode: str = "random"
    ratio: float | None = None
    ratio_range: tuple[float, float] = (0.0, 0.7)
    boundary_ratio_range: tuple[float, float] = (0.0, 0.5)
    grid_counts: tuple[int, ...] = (25, 20, 10, 8)
    grid_count: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        _check_choice("mask.mode", self.mode, MASK_MODES)
        if self.ratio is not None:
            _check_float("mask.ratio", self.ratio, 0.0, 1.0)
            object.__setattr__(self, "ratio", float(self.ratio))
        object.__setattr__(self, "ratio_range", _check_range("mask.ratio_range", self.ratio_range))
        object.__setattr__(
            self, "boundary_ratio_range", _check_range("mask.boundary_ratio_range", self.boundary_ratio_range)
        )
        counts = self.grid_counts
        if isinstance(counts, (str, bytes)) or not isinstance(counts, (tuple, list)) or not counts:
            raise ConfigError(f"mask.grid_counts must be a non-empty list of integers >= 1; got {counts!r}")
        for n in counts:
            _check_int("mask.grid_counts", n, 1)
        object.__setattr__(self, "grid_counts", tuple(int(n) for n in counts))
        _check_int("mask.grid_count", self.grid_count, 2)
        _check_int("mask.seed", self.seed, 0)

    def replace(self, **changes: Any) -> MaskConfig:
        """A copy with ``changes`` (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict, JSON/TOML-ready (``ratio`` omitted while ``None``)."""
        data = dataclasses.asdict(self)
        if data["ratio"] is None:
            del data["ratio"]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MaskConfig:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys raise ``ValueError``."""
        _unknown_keys(cls, data)
        return cls(**dict(data))


@dataclass(frozen=True)
class MAEConfig:
    """The HD-map prior: a ViT masked autoencoder over the 4-channel map raster (:class:`~.mae.MapMAE`).

    Defaults are P-MapNet's ``vit_base_patch8`` head (MODEL_REFERENCE.md, "HD prior"): ``patch`` 8,
    ``embed_dim`` 768, ``depth`` 12, ``heads`` 12, ``mlp_ratio`` 4, ``qkv_bias``; ``dropout`` on the
    position embedding, the attention output projection and the MLP (timm's ``drop_rate``; 0 in the
    reference). ``decoder_width`` / ``decoder_blocks``: the BEV decoder (as :class:`ModelConfig`);
    ``variant``: ``reference`` (P-MapNet's structure) or ``fast`` (cheaper upsampling and decoder, see
    :mod:`pmapnet.models.mae`); ``embed_out`` / ``n_direction`` / ``n_classes``: the heads (16, 37, 3);
    ``mask``: the pre-training masking (:class:`MaskConfig`). Bad values raise
    :class:`~sdprior.errors.ConfigError` naming ``mae.<field>`` (``mask.<field>`` for the mask).
    """

    patch: int = 8
    embed_dim: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    dropout: float = 0.0
    decoder_width: int = 64
    decoder_blocks: int = 2
    variant: str = "reference"
    embed_out: int = DEFAULT_EMBED_DIM
    n_direction: int = DEFAULT_N_DIRECTION
    n_classes: int = N_CLASSES
    mask: MaskConfig = field(default_factory=MaskConfig)

    def __post_init__(self) -> None:
        for name in ("patch", "embed_dim", "heads", "decoder_width", "decoder_blocks", "embed_out", "n_direction"):
            _check_int(f"mae.{name}", getattr(self, name), 1)
        _check_int("mae.n_classes", self.n_classes, 1)
        _check_int("mae.depth", self.depth, 0)
        if self.embed_dim % self.heads:
            raise ConfigError(f"mae.embed_dim ({self.embed_dim}) must be a multiple of mae.heads ({self.heads})")
        _check_float("mae.mlp_ratio", self.mlp_ratio, 1e-6)
        _check_float("mae.dropout", self.dropout, 0.0, 1.0, high_open=True)
        if not isinstance(self.qkv_bias, bool):
            raise ConfigError(f"mae.qkv_bias must be true or false; got {self.qkv_bias!r}")
        _check_choice("mae.variant", self.variant, VARIANTS)
        if isinstance(self.mask, Mapping):
            object.__setattr__(self, "mask", MaskConfig.from_dict(self.mask))
        if not isinstance(self.mask, MaskConfig):
            raise ConfigError(f"mae.mask must be a MaskConfig or a mapping; got {type(self.mask).__name__}")

    @property
    def seg_channels(self) -> int:
        """Input and segmentation-head channels: background + the HD classes."""
        return self.n_classes + 1

    def replace(self, **changes: Any) -> MAEConfig:
        """A copy with ``changes`` (validated); ``mask`` may be a mapping of its fields to change."""
        if isinstance(changes.get("mask"), Mapping):
            changes["mask"] = dataclasses.replace(self.mask, **changes["mask"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (nested ``mask``), JSON/TOML-ready."""
        data = dataclasses.asdict(self)
        data["mask"] = self.mask.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MAEConfig:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys raise ``ValueError``."""
        _unknown_keys(cls, data)
        values = dict(data)
        if isinstance(values.get("mask"), Mapping):
            values["mask"] = MaskConfig.from_dict(values["mask"])
        return cls(**values)


#: a tiny MAE for unit tests (32 × 64 canvases, patch 8: 32 tokens)
MAE_TINY = MAEConfig(embed_dim=32, depth=1, heads=2, mlp_ratio=2.0, decoder_width=8, decoder_blocks=1, variant="fast")
#: a CPU-sized MAE at 120 × 60 m @0.3 m (configs/cpu-small.toml), fast variant
MAE_CPU_SMALL = MAEConfig(embed_dim=64, depth=2, heads=4, decoder_width=16, variant="fast")
