"""Model configuration: :class:`ModelConfig` (``[model]``: the SD-prior model and its BEV source) and
:class:`ObservedConfig` (``[model.observed]``: the SIMULATED onboard perception of the ``observed``
source), with the presets :data:`CPU_SMALL` and :data:`TINY`. Torch-free.

Defaults give P-MapNet's SD-prior model (``PMapNet_SD``, C+L input: C = 192) at its reference sizes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

from sdprior.classes import N_CLASSES
from sdprior.settings import N_DIRECTION_CLASSES

from .. import registry
from . import fields as f

#: model variants: P-MapNet's structure, or the faster one with the same inputs and outputs
VARIANTS: tuple[str, ...] = ("reference", "fast")
#: built-in SD fusion modes (the paper's ablation; :data:`pmapnet.registry.FUSIONS`)
FUSION_MODES: tuple[str, ...] = tuple(registry.FUSIONS)
#: how the SD map enters the fusion (``model.sd_input``)
SD_INPUTS: tuple[str, ...] = ("raster", "tokens", "both")
#: built-in BEV sources (:data:`pmapnet.registry.BEV_SOURCES`)
BEV_SOURCES: tuple[str, ...] = tuple(registry.BEV_SOURCES)
#: instance embedding size and direction classes (36 bins of 10 degrees + "none") of P-MapNet's heads
DEFAULT_INSTANCE_DIM = 16
DEFAULT_N_DIRECTION = N_DIRECTION_CLASSES + 1


@dataclass(frozen=True)
class ObservedConfig(f.Table):
    """Parameters of the SIMULATED onboard perception (``bev_source = "observed"``), metres / pixels.

    See :class:`pmapnet.models.bev.simulated.SimulatedObservation` for what is simulated and what is not.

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

    TABLE: ClassVar[str] = "model.observed"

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
            f.float_in(self, name, 0.0)
        for name in ("cell_m", "occluder_min_m", "fp_cell_m"):
            f.float_in(self, name, 1e-6)
        f.float_in(self, "occluder_max_m", float(self.occluder_min_m))
        f.float_in(self, "instance_dropout", 0.0, 1.0)
        f.float_in(self, "false_positive_rate", 0.0, 1.0)
        f.int_at_least(self, "occluders", 0)
        f.int_at_least(self, "stem_channels", 1)
        f.boolean(self, "visibility_channel")

    @property
    def n_channels(self) -> int:
        """Channels of the observed raster: the HD classes (+ visibility)."""
        return N_CLASSES + int(self.visibility_channel)


@dataclass(frozen=True)
class LidarConfig(f.Table):
    """The PointPillars LiDAR encoder (``bev_source = "lidar"``, :mod:`pmapnet.models.bev.pointpillars`).

    - ``variant``: ``reference`` (P-MapNet's encoder: 4,040,000 parameters at width 64, C = 128) or
      ``fast`` (same inputs and outputs); ``""`` = ``model.variant``.
    - ``width``: PointNet output and first-stage width w (P-MapNet: 64; the stages are w, 2w, 4w).
    - ``channels``: the LiDAR share of ``model.bev_channels`` in a combined source (``lidar+observed``;
      P-MapNet C+L: 128 of 192); alone, the encoder gives all ``model.bev_channels``.
    - ``z_range_m``: the one z cell of the pillars, metres in the ego frame (P-MapNet: -10 to 10).
    """

    TABLE: ClassVar[str] = "model.lidar"

    variant: str = ""
    width: int = 64
    channels: int = 128
    z_range_m: tuple[float, float] = (-10.0, 10.0)

    def __post_init__(self) -> None:
        if self.variant != "":
            f.choice(self, "variant", VARIANTS)
        f.int_at_least(self, "width", 1)
        f.int_at_least(self, "channels", 1)
        z = self.z_range_m
        if not (
            isinstance(z, (list, tuple))
            and len(z) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in z)
            and z[0] < z[1]
        ):
            raise f.fail(self, "z_range_m", f"must be two finite numbers low < high (metres); got {z!r}")
        f.setfield(self, "z_range_m", (float(z[0]), float(z[1])))


#: nuScenes camera order of P-MapNet/HDMapNet (one view MLP per slot, in this order)
NUSCENES_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)


@dataclass(frozen=True)
class CameraConfig(f.Table):
    """The camera BEV encoder (``bev_source = "camera"``, :mod:`pmapnet.models.bev.camera`).

    - ``variant``: ``reference`` (P-MapNet's camera branch: EfficientNet-B0, one view MLP per camera;
      68.74 M parameters at 120 x 60 m with 6 cameras) or ``fast`` (a half-width, half-depth EfficientNet
      and one shared, narrower view MLP; same inputs and outputs); ``""`` = ``model.variant``.
    - ``channels``: the camera share of ``model.bev_channels`` in a combined source (``camera+lidar``;
      P-MapNet C+L: 64 of 192); alone, the encoder gives all ``model.bev_channels``.
    - ``cameras``: camera slots, in this order (each has its own view MLP in the reference variant; the data
      loader gives the images in this order): P-MapNet's nuScenes six by default.
    - ``image_size``: (height, width) pixels the images are resized to (P-MapNet: 128 x 352 from 900 x 1600),
      multiples of 32 (EfficientNet's 1/32 stage).
    - ``weights``: a file of EfficientNet-B0 weights for the trunk (efficientnet_pytorch's
      ``efficientnet-b0-355c32eb.pth``, or a state dict with that model's keys); ``""``: random
      initialisation (nothing is downloaded).
    - ``view_downsample``: the view MLP's BEV grid is the model grid / this factor (P-MapNet: 5).
    - ``view_hidden``: hidden width of the ``fast`` variant's shared view MLP (the reference's is the BEV
      grid size, H/5 x W/5).
    """

    TABLE: ClassVar[str] = "model.camera"

    variant: str = ""
    channels: int = 64
    cameras: tuple[str, ...] = NUSCENES_CAMERAS
    image_size: tuple[int, int] = (128, 352)
    weights: str = ""
    view_downsample: int = 5
    view_hidden: int = 512

    def __post_init__(self) -> None:
        if self.variant != "":
            f.choice(self, "variant", VARIANTS)
        f.int_at_least(self, "channels", 1)
        f.int_at_least(self, "view_downsample", 1)
        f.int_at_least(self, "view_hidden", 1)
        f.text(self, "weights", "a file path (or empty: random initialisation)")
        names = self.cameras
        if (
            not isinstance(names, (list, tuple))
            or not names
            or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names)
        ):
            raise f.fail(self, "cameras", f"must be a list of distinct camera names; got {names!r}")
        f.setfield(self, "cameras", tuple(names))
        size = self.image_size
        if not (
            isinstance(size, (list, tuple))
            and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 32 and v % 32 == 0 for v in size)
        ):
            raise f.fail(
                self,
                "image_size",
                f"must be [height, width] in pixels, multiples of 32 (e.g. [128, 352]); got {size!r}",
            )
        f.setfield(self, "image_size", (int(size[0]), int(size[1])))


@dataclass(frozen=True)
class ModelConfig(f.Table):
    """The model: BEV source → SD fusion → BEV decoder with three heads (seg 4, instance embedding 16,
    direction 37).

    - ``bev_channels`` C of the BEV map (P-MapNet C+L: 192, camera only: 64); ``sd_channels`` C_sd >= 1.
    - ``fusion``: a built-in fusion mode (:data:`FUSION_MODES`) or a plug-in ``module:Class``;
      ``variant``: ``reference`` (P-MapNet's structure and size) or ``fast`` (same inputs/outputs, see
      :mod:`pmapnet.models.fusion`); ``bev_source``: a built-in source (:data:`BEV_SOURCES`) or a plug-in
      ``module:Class`` (a :class:`pmapnet.BEVSource` subclass).
    - attention: ``d_model`` 64, ``heads`` 8 (attention heads), ``ffn`` 192, ``layers`` 2, ``dropout`` 0.1
      (P-MapNet's code); ``attn_dropout``: dropout of the attention probabilities; ``None`` = ``dropout``
      for the reference variant (P-MapNet), 0 for the fast one (on the CPU it forces PyTorch's slow math
      attention kernel); ``downsample`` 8: BEV → token grid factor (log2(downsample) stride-2 convs).
    - ``sd_hidden``: first width of the SD conv encoder (P-MapNet: 32, then ``d_model``).
    - ``decoder_width`` w: ResNet-18-style decoder widths w, 2w, 4w (P-MapNet: 64 → 64/128/256, heads
      4w → 2w); ``decoder_blocks``: residual blocks per stage (ResNet-18: 2).
    - ``instance_dim``: channels of the instance-embedding head (P-MapNet: 16; called ``embed_dim`` before
      0.3, which is still read).
    - ``bev_source`` may combine sources, P-MapNet's C+L: ``lidar+observed`` (or ``lidar+my_mod:MyBEV``)
      concatenates their channels in that order (:mod:`pmapnet.models.bev.combined`); ``bev_split``
      gives each part's channels (their sum is ``bev_channels``); empty: a ``lidar`` part takes
      ``lidar.channels``, a ``camera`` part ``camera.channels`` (``camera+lidar``: 64 + 128 = 192, P-MapNet's
      C+L) and the others share the rest equally (:meth:`bev_parts`).
    - ``lidar``: the PointPillars encoder (:class:`LidarConfig`); ``camera``: the camera encoder
      (:class:`CameraConfig`).
    - ``sd_dropout``: training only, the fraction of samples whose SD input is zeroed (seeded by
      ``seed``, the sample index and the epoch; polyline tokens: all masked). ``seed`` also seeds the
      observed simulation.
    - ``sd_input``: how the SD map enters the fusion (:data:`SD_INPUTS`): ``raster`` (P-MapNet), ``tokens``
      (polyline tokens, :mod:`pmapnet.models.sd_tokens`; the cache must be built with ``sdprior cache
      --sd-vectors``), ``both`` (raster and token keys together); tokens need the ``cross-attn`` fusion.
      ``token_layers``: transformer layers over the tokens (0: none); ``token_attributes``: embed the OSM
      attributes (False: geometry only, the ablation); ``token_vocab``: the attribute vocabulary sizes
      (empty: sdprior's, recorded in a run when it starts).
    """

    TABLE: ClassVar[str] = "model"
    RENAMED: ClassVar[dict[str, str]] = {"embed_dim": "instance_dim"}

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
    instance_dim: int = DEFAULT_INSTANCE_DIM
    n_direction: int = DEFAULT_N_DIRECTION
    n_classes: int = N_CLASSES
    downsample: int = 8
    sd_hidden: int = 32
    decoder_width: int = 64
    decoder_blocks: int = 2
    sd_dropout: float = 0.0
    seed: int = 0
    bev_split: tuple[int, ...] = ()
    sd_input: str = "raster"
    token_layers: int = 0
    token_attributes: bool = True
    token_vocab: tuple[int, ...] = ()
    observed: ObservedConfig = field(default_factory=ObservedConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        for name in (
            "bev_channels",
            "sd_channels",
            "d_model",
            "heads",
            "ffn",
            "instance_dim",
            "n_direction",
            "n_classes",
            "sd_hidden",
            "decoder_width",
            "decoder_blocks",
        ):
            f.int_at_least(self, name, 1)
        f.int_at_least(self, "layers", 0)
        f.int_at_least(self, "seed", 0)
        f.int_at_least(self, "downsample", 2)
        if self.downsample & (self.downsample - 1):
            raise f.fail(self, "downsample", f"must be a power of two (2, 4, 8, 16...); got {self.downsample!r}")
        if self.d_model % 2:
            raise f.fail(
                self, "d_model", f"must be even (sine position embedding: d_model/2 per axis); got {self.d_model}"
            )
        if self.d_model % self.heads:
            raise f.fail(self, "d_model", f"({self.d_model}) must be a multiple of model.heads ({self.heads})")
        f.float_in(self, "dropout", 0.0, 1.0, high_open=True)
        if self.attn_dropout is not None:
            f.float_in(self, "attn_dropout", 0.0, 1.0, high_open=True)
        f.float_in(self, "sd_dropout", 0.0, 1.0)
        if not registry.known(registry.FUSIONS, self.fusion):
            choices = registry.describe_choices(registry.FUSIONS)
            raise f.fail(self, "fusion", f": unknown value {self.fusion!r}; use one of: {choices}")
        for part in registry.bev_parts(self.bev_source):
            if not registry.known(registry.BEV_SOURCES, part):
                choices = registry.describe_choices(registry.BEV_SOURCES)
                raise f.fail(
                    self, "bev_source", f": unknown value {part!r}; use one of: {choices}, or several joined by '+'"
                )
        f.choice(self, "variant", VARIANTS)
        f.nested(self, "observed", ObservedConfig)
        f.nested(self, "lidar", LidarConfig)
        f.nested(self, "camera", CameraConfig)
        if not isinstance(self.bev_split, (list, tuple)) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in self.bev_split
        ):
            raise f.fail(self, "bev_split", f"must be a list of integers (channels per source); got {self.bev_split!r}")
        f.setfield(self, "bev_split", tuple(self.bev_split))
        self.bev_parts()  # validates the split
        f.choice(self, "sd_input", SD_INPUTS)
        f.int_at_least(self, "token_layers", 0)
        f.boolean(self, "token_attributes")
        if not isinstance(self.token_vocab, (list, tuple)) or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in self.token_vocab
        ):
            raise f.fail(self, "token_vocab", f"must be a list of positive integers; got {self.token_vocab!r}")
        f.setfield(self, "token_vocab", tuple(self.token_vocab))
        if self.sd_input != "raster" and self.fusion in ("none", "concat", "cnn-concat"):
            raise f.fail(
                self,
                "sd_input",
                f"{self.sd_input!r} needs the cross-attn fusion (fusion {self.fusion!r} reads the SD raster only); "
                "use model.fusion 'cross-attn' or model.sd_input 'raster'",
            )

    def bev_parts(self) -> tuple[tuple[str, int], ...]:
        """(source name, its channels) of each part of ``bev_source`` (one part: all ``bev_channels``);
        see the class docstring for the split. One-line ConfigError for a split that does not add up."""
        parts = registry.bev_parts(self.bev_source)
        c = self.bev_channels
        if len(set(parts)) != len(parts):
            raise f.fail(self, "bev_source", f"names a source twice ({self.bev_source!r}); each part once")
        if self.bev_split:
            split = self.bev_split
            if len(split) != len(parts) or any(v < 1 for v in split) or sum(split) != c:
                raise f.fail(
                    self,
                    "bev_split",
                    f"{list(split)} must give one positive channel count per part of {self.bev_source!r} "
                    f"({len(parts)}) summing to model.bev_channels ({c})",
                )
            return tuple(zip(parts, split))
        if len(parts) == 1:
            return ((parts[0], c),)
        own = {"lidar": self.lidar.channels, "camera": self.camera.channels}
        fixed = {p: own[p] for p in parts if p in own}
        others = [p for p in parts if p not in fixed]
        rest = c - sum(fixed.values())
        own_text = " + ".join(f"model.{p}.channels ({fixed[p]})" for p in fixed)
        if not others:
            if rest != 0:
                raise f.fail(
                    self,
                    "bev_channels",
                    f"({c}) must equal {own_text} = {sum(fixed.values())} for {self.bev_source!r}; set "
                    "model.bev_channels, the parts' channels or model.bev_split",
                )
            return tuple((p, fixed[p]) for p in parts)
        if rest < len(others) or rest % len(others):
            raise f.fail(
                self,
                "bev_channels",
                f"({c}) minus {own_text} leaves {rest} channels, which do not "
                f"divide evenly among the {len(others)} other source(s) of {self.bev_source!r}; set "
                "model.bev_channels or model.bev_split",
            )
        share = rest // len(others)
        return tuple((p, fixed.get(p, share)) for p in parts)

    @property
    def seg_channels(self) -> int:
        """Segmentation head channels: background + the HD classes."""
        return self.n_classes + 1

    @property
    def uses_sd(self) -> bool:
        """Whether the SD raster enters the model (every fusion but ``none``)."""
        return self.fusion != "none"


#: a CPU-sized model at 120 x 60 m @0.3 m (configs/cpu-small.toml): 760,193 post-BEV parameters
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
    lidar=LidarConfig(width=4, channels=4),
    camera=CameraConfig(channels=4, cameras=("CAM_FRONT", "CAM_BACK"), image_size=(32, 64), view_hidden=16),
)
