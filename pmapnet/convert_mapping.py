"""P-MapNet's state-dict names mapped onto ours, torch-free: the table of :class:`Rule` rows, the
:class:`Part` s that are reported instead of imported, which P-MapNet model a state dict holds
(:func:`detect`), where a BEV source's sensor parts live (:func:`camera_prefix`, :func:`lidar_prefix`), the
rules and parts of an import (:func:`tables`) and the configuration sizes a state dict fixes
(:func:`checkpoint_sizes`). What the mapping is, and how it was verified against P-MapNet's code:
:mod:`pmapnet.convert`, which applies it.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from . import registry
from .errors import ConfigError, RunError

#: the run kinds a P-MapNet checkpoint can become
IMPORT_KINDS = ("sd", "refine", "mae-pretrain")

# -- the mapping -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rule:
    """One row of the table: P-MapNet's name pattern ``source`` → ours ``target``; ``transform`` names
    what is done to the tensor (``""``: copied as it is; ``"drop-last-token"``: ``t[:, :-1]``)."""

    source: str
    target: str
    transform: str = ""

    def to_target(self, name: str) -> str | None:
        """Our name for P-MapNet's ``name`` (None when the row does not match it)."""
        return _translate(self.source, self.target, name)

    def to_source(self, name: str) -> str | None:
        """P-MapNet's name for our ``name`` (None when the row does not match it)."""
        return _translate(self.target, self.source, name)


_FIELD = re.compile(r"\{(\w+)(\*?)\}")


@functools.cache
def _pattern(template: str) -> re.Pattern[str]:
    parts, pos = [], 0
    for m in _FIELD.finditer(template):
        parts.append(re.escape(template[pos : m.start()]))
        parts.append(f"(?P<{m.group(1)}>{'.+' if m.group(2) else '[^.]+'})")
        pos = m.end()
    parts.append(re.escape(template[pos:]))
    return re.compile("".join(parts))


def _translate(pattern: str, template: str, name: str) -> str | None:
    m = _pattern(pattern).fullmatch(name)
    if m is None:
        return None
    return _FIELD.sub(lambda f: m.group(f.group(1)), template)


def _nest(source_prefix: str, target_prefix: str, rows: Iterable[Rule]) -> tuple[Rule, ...]:
    return tuple(Rule(source_prefix + r.source, target_prefix + r.target, r.transform) for r in rows)


#: P-MapNet's ``BevEncode`` (model/utils/base.py: torchvision resnet18's conv1 replaced, bn1, layer1-3;
#: ``up1`` = Up: Upsample, conv 0 + BN 1 + ReLU, conv 3 + BN 4 + ReLU; ``up2`` = Upsample 0, conv 1 + BN 2
#: + ReLU 3, conv 4; ``_embedded`` and ``_direction`` the same) → our ReferenceDecoder
#: (pmapnet/models/decoder.py: ``stem``, ``trunk``, ``heads.0`` seg / ``.1`` embedding / ``.2`` direction)
BEV_ENCODE: tuple[Rule, ...] = (
    Rule("conv1.weight", "stem.0.weight"),
    Rule("bn1.{leaf}", "stem.1.{leaf}"),
    Rule("layer{n}.{rest*}", "trunk.layer{n}.{rest*}"),
    Rule("up1.conv.0.{leaf}", "heads.0.up1.conv.0.0.{leaf}"),
    Rule("up1.conv.1.{leaf}", "heads.0.up1.conv.0.1.{leaf}"),
    Rule("up1.conv.3.{leaf}", "heads.0.up1.conv.1.0.{leaf}"),
    Rule("up1.conv.4.{leaf}", "heads.0.up1.conv.1.1.{leaf}"),
    Rule("up2.1.{leaf}", "heads.0.conv.0.{leaf}"),
    Rule("up2.2.{leaf}", "heads.0.conv.1.{leaf}"),
    Rule("up2.4.{leaf}", "heads.0.out.{leaf}"),
    Rule("up1_embedded.conv.0.{leaf}", "heads.1.up1.conv.0.0.{leaf}"),
    Rule("up1_embedded.conv.1.{leaf}", "heads.1.up1.conv.0.1.{leaf}"),
    Rule("up1_embedded.conv.3.{leaf}", "heads.1.up1.conv.1.0.{leaf}"),
    Rule("up1_embedded.conv.4.{leaf}", "heads.1.up1.conv.1.1.{leaf}"),
    Rule("up2_embedded.1.{leaf}", "heads.1.conv.0.{leaf}"),
    Rule("up2_embedded.2.{leaf}", "heads.1.conv.1.{leaf}"),
    Rule("up2_embedded.4.{leaf}", "heads.1.out.{leaf}"),
    Rule("up1_direction.conv.0.{leaf}", "heads.2.up1.conv.0.0.{leaf}"),
    Rule("up1_direction.conv.1.{leaf}", "heads.2.up1.conv.0.1.{leaf}"),
    Rule("up1_direction.conv.3.{leaf}", "heads.2.up1.conv.1.0.{leaf}"),
    Rule("up1_direction.conv.4.{leaf}", "heads.2.up1.conv.1.1.{leaf}"),
    Rule("up2_direction.1.{leaf}", "heads.2.conv.0.{leaf}"),
    Rule("up2_direction.2.{leaf}", "heads.2.conv.1.{leaf}"),
    Rule("up2_direction.4.{leaf}", "heads.2.out.{leaf}"),
)

#: P-MapNet's ``PMapNet_SD`` (model/pmapnet_sd.py; conv_osm / conv_bev / conv_up: conv 0, ReLU 1, conv 2,
#: ReLU 3, conv 4 + BN 5; SDMapCrossAttn of model/utils/sdmap_cross_attn.py) → our PMapNet with the
#: ``cross-attn`` fusion (pmapnet/models/fusion/cross_attn.py + blocks.py: the same Sequential indices)
SD_MODEL: tuple[Rule, ...] = (
    Rule("conv_osm.{i}.{leaf}", "post_bev.sd_encoder.{i}.{leaf}"),
    Rule("conv_bev.{i}.{leaf}", "post_bev.bev_encoder.{i}.{leaf}"),
    Rule("input_proj.{leaf}", "post_bev.input_proj.{leaf}"),
    Rule("sdmap_crossattn.layers.{n}.self_attn.{rest*}", "post_bev.attention.layers.{n}.self_attn.{rest*}"),
    Rule("sdmap_crossattn.layers.{n}.multihead_attn.{rest*}", "post_bev.attention.layers.{n}.cross_attn.{rest*}"),
    Rule("sdmap_crossattn.layers.{n}.linear1.{leaf}", "post_bev.attention.layers.{n}.linear1.{leaf}"),
    Rule("sdmap_crossattn.layers.{n}.linear2.{leaf}", "post_bev.attention.layers.{n}.linear2.{leaf}"),
    Rule("sdmap_crossattn.layers.{n}.norm1.{leaf}", "post_bev.attention.layers.{n}.norm1.{leaf}"),
    Rule("sdmap_crossattn.layers.{n}.norm2.{leaf}", "post_bev.attention.layers.{n}.norm2.{leaf}"),
    Rule("sdmap_crossattn.layers.{n}.norm3.{leaf}", "post_bev.attention.layers.{n}.norm3.{leaf}"),
    Rule("sdmap_crossattn.norm.{leaf}", "post_bev.attention.norm.{leaf}"),
    Rule("conv_up.{i}.{leaf}", "post_bev.up.{i}.{leaf}"),
    *_nest("bevencode.", "post_bev.decoder.", BEV_ENCODE),
)

#: P-MapNet's ``MapVisionTransformer`` (model/utils/map_mae_head.py, a timm 0.9.12 VisionTransformer:
#: blocks of norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2; conv_up = ConvT 0, ConvT 1, Upsample 2,
#: ConvBNReLU 3 without ReLU; bev_head = BevEncode) → our MapMAE (pmapnet/models/hd_prior/mae.py, reference)
MAE_HEAD: tuple[Rule, ...] = (
    Rule("map_patch_embed.proj.{leaf}", "patch_embed.{leaf}"),
    Rule("pos_embed", "pos_embed", "drop-last-token"),
    Rule("blocks.{n}.norm1.{leaf}", "blocks.{n}.norm1.{leaf}"),
    Rule("blocks.{n}.attn.qkv.{leaf}", "blocks.{n}.attn.qkv.{leaf}"),
    Rule("blocks.{n}.attn.proj.{leaf}", "blocks.{n}.attn.proj.{leaf}"),
    Rule("blocks.{n}.norm2.{leaf}", "blocks.{n}.norm2.{leaf}"),
    Rule("blocks.{n}.mlp.fc1.{leaf}", "blocks.{n}.mlp.0.{leaf}"),
    Rule("blocks.{n}.mlp.fc2.{leaf}", "blocks.{n}.mlp.3.{leaf}"),
    Rule("norm.{leaf}", "norm.{leaf}"),
    Rule("conv_up.0.{leaf}", "up.0.{leaf}"),
    Rule("conv_up.1.{leaf}", "up.1.{leaf}"),
    Rule("conv_up.3.conv.weight", "proj.weight"),
    Rule("conv_up.3.bn.{leaf}", "proj_bn.{leaf}"),
    *_nest("bev_head.", "decoder.", BEV_ENCODE),
)

#: P-MapNet's ``PointPillarEncoder`` (model/utils/pointpillar.py: ``pn`` = PointNet, ``block1-3``, ``up1-3``,
#: ``conv_out``) → our reference :class:`~pmapnet.models.bev.pointpillars.PointPillarsBEV` (``pn``, and the
#: same module names under ``trunk``). ``swap-xy`` transposes each 2-D kernel: P-MapNet convolves the (x, y)
#: pillar grid and transposes at the end, ours the (y, x) raster (1-D PointNet kernels and BN are unchanged).
POINT_PILLARS: tuple[Rule, ...] = (
    Rule("pn.{rest*}", "pn.{rest*}"),
    Rule("{rest*}", "trunk.{rest*}", "swap-xy"),
)

#: P-MapNet's camera branch (model/pmapnet_sd.py: ``camencode`` = CamEncode, EfficientNet-B0 ``trunk`` + ``up1``;
#: ``view_fusion`` = ViewTransformation, one MLP per camera) → our reference
#: :class:`~pmapnet.models.bev.camera.CameraBEV`, which uses the same names (its IPM holds no tensors)
CAMERA_BRANCH: tuple[Rule, ...] = (
    Rule("camencode.{rest*}", "camencode.{rest*}"),
    Rule("view_fusion.{rest*}", "view_fusion.{rest*}"),
)
#: EfficientNet-B0's classifier head, which P-MapNet builds and never runs (``extract_endpoints``)
CAMERA_HEAD_PREFIXES = ("camencode.trunk._conv_head.", "camencode.trunk._bn1.", "camencode.trunk._fc.")

#: the name prefixes of PMapNet_SD's post-BEV modules (what SD_MODEL maps)
SD_PREFIXES = ("conv_osm.", "conv_bev.", "input_proj.", "sdmap_crossattn.", "conv_up.", "bevencode.")


@dataclass(frozen=True)
class Part:
    """A part of P-MapNet's checkpoint that is not imported: its name, what it is, its name prefixes
    (``"x."``) or exact names."""

    name: str
    what: str
    prefixes: tuple[str, ...]

    def holds(self, key: str) -> bool:
        return any(key.startswith(p) if p.endswith(".") else key == p for p in self.prefixes)


CAMERA = Part(
    "camera encoder",
    "EfficientNet-B0 image encoder and per-camera MLP view transformer; imported only when model.bev_source "
    "has a 'camera' part (of the reference variant)",
    ("camencode.", "view_fusion."),
)
CAMERA_HEAD = Part(
    "unused camera head",
    "EfficientNet-B0's conv head, batch norm and classifier: built by P-MapNet, never run",
    CAMERA_HEAD_PREFIXES,
)
LIDAR = Part(
    "LiDAR encoder",
    "PointPillars; imported only when model.bev_source has a 'lidar' part (of the reference variant)",
    ("pp.",),
)


def _unused(mae: str) -> Part:
    return Part(
        "unused",
        "never read by P-MapNet's forward: timm's own patch embedding and classifier, the class token "
        "(and the last pos_embed row)",
        (f"{mae}patch_embed.", f"{mae}head.", f"{mae}cls_token", f"{mae}fc_norm."),
    )


# -- what a checkpoint is -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Which P-MapNet model a state dict holds: ``model`` (``PMapNet_SD``, ``PMapNet_HD``,
    ``MapVisionTransformer``), whether it has the SD model, and the prefix of its MAE (None: no MAE)."""

    model: str
    has_sd: bool
    mae_prefix: str | None


def detect(state: Mapping[str, Any], source: str = "checkpoint") -> Layout:
    """The P-MapNet model of a state dict (names without ``module.``); one-line RunError for another model."""
    has_sd = any(k.startswith(p) for k in state for p in ("conv_osm.", "sdmap_crossattn."))
    if has_sd and "mae_head.map_patch_embed.proj.weight" in state:
        return Layout("PMapNet_HD", True, "mae_head.")
    if has_sd:
        return Layout("PMapNet_SD", True, None)
    if "map_patch_embed.proj.weight" in state and any(k.startswith("bev_head.") for k in state):
        return Layout("MapVisionTransformer", False, "")
    shown = ", ".join(list(state)[:3])
    raise RunError(
        f"{source} is not a P-MapNet PMapNet_SD / PMapNet_HD / MAE pre-training state dict (it has no conv_osm, "
        f"sdmap_crossattn or map_patch_embed weights; its first keys: {shown})"
    )


def camera_prefix(bev_source: str) -> str | None:
    """Where the ``camera`` part of a BEV source lives in the SD model's state dict (``bev_source.`` alone,
    ``bev_source.parts.0.`` first in a combination), None without one; it must come first (P-MapNet's
    channel order: camera, then LiDAR), a one-line ConfigError otherwise."""
    parts = registry.bev_parts(bev_source)
    if "camera" not in parts:
        return None
    if parts[0] != "camera" or parts.count("camera") > 1:
        raise ConfigError(
            f"model.bev_source is {bev_source!r}: P-MapNet concatenates its camera BEV then its LiDAR BEV, so the "
            "'camera' part must come first, once (e.g. 'camera+lidar')",
            key="model.bev_source",
        )
    return "bev_source." if len(parts) == 1 else "bev_source.parts.0."


def lidar_prefix(bev_source: str) -> str | None:
    """Where the ``lidar`` part of a BEV source lives in the SD model's state dict (``bev_source.`` alone,
    ``bev_source.parts.K.`` in a combination), None without one.

    P-MapNet's C+L model concatenates its camera BEV (64 channels) THEN its LiDAR BEV (128), and its
    post-BEV weights expect that channel order, so the LiDAR part must be named last
    (``camera+lidar``, ``observed+lidar``): a one-line ConfigError otherwise."""
    parts = registry.bev_parts(bev_source)
    if "lidar" not in parts:
        return None
    if parts[-1] != "lidar" or parts.count("lidar") > 1:
        raise ConfigError(
            f"model.bev_source is {bev_source!r}: P-MapNet concatenates its camera BEV then its LiDAR BEV, so the "
            "'lidar' part must come last, once (e.g. 'camera+lidar' or 'observed+lidar')",
            key="model.bev_source",
        )
    return "bev_source." if len(parts) == 1 else f"bev_source.parts.{len(parts) - 1}."


def tables(
    kind: str,
    layout: Layout,
    source: str = "checkpoint",
    lidar_at: str | None = None,
    camera_at: str | None = None,
) -> tuple[tuple[Rule, ...], tuple[Part, ...]]:
    """The rules that map a ``layout`` checkpoint onto a run of ``kind``, and the parts not imported.
    ``lidar_at`` / ``camera_at``: the prefixes of the SD model's LiDAR / camera encoders
    (:func:`lidar_prefix`, :func:`camera_prefix`), whose weights then come from P-MapNet's ``pp.*`` /
    ``camencode.*`` and ``view_fusion.*``."""
    mae = layout.mae_prefix
    if kind == "mae-pretrain":
        lidar_at = camera_at = None
    not_imported = ([CAMERA] if camera_at is None else [CAMERA_HEAD]) + ([LIDAR] if lidar_at is None else [])
    sd_rules = SD_MODEL
    if lidar_at is not None:
        sd_rules += _nest("pp.", lidar_at, POINT_PILLARS)
    if camera_at is not None:
        sd_rules += _nest("", camera_at, CAMERA_BRANCH)
    if mae is not None and kind != "sd":
        not_imported.append(_unused(mae))
    if kind in ("sd", "refine") and not layout.has_sd:
        raise RunError(
            f"{source} is P-MapNet's MAE pre-training model (no SD-prior model): import it as an 'mae-pretrain' run"
        )
    if kind == "sd":
        if mae is not None:
            not_imported.append(Part("HD prior", "the MAE head; an import as a 'refine' run holds it", (mae,)))
        return sd_rules, tuple(not_imported)
    if mae is None:
        raise RunError(
            f"{source} is P-MapNet's PMapNet_SD (no MAE head, mae_head.*): a {kind!r} run needs PMapNet_HD's; "
            "import it as an 'sd' run"
        )
    if kind == "mae-pretrain":
        if layout.has_sd:
            sd_parts = SD_PREFIXES
            not_imported.append(Part("SD-prior model", "an import as an 'sd' or 'refine' run holds it", sd_parts))
        return _nest(mae, "mae.", MAE_HEAD), tuple(not_imported)
    if kind == "refine":
        return _nest("", "sd_model.", sd_rules) + _nest(mae, "mae.", MAE_HEAD), tuple(not_imported)
    raise ConfigError(f"kind: unknown value {kind!r}; use one of: {', '.join(IMPORT_KINDS)}", key="kind")


def default_kind(layout: Layout) -> str:
    """The run kind of a checkpoint when none is asked for."""
    if not layout.has_sd:
        return "mae-pretrain"
    return "sd" if layout.mae_prefix is None else "refine"


def _count(prefix: str, state: Mapping[str, Any], pattern: str) -> int | None:
    """The number of distinct integers ``n`` in names ``prefix + pattern.format(n)...`` (None: none)."""
    rx = re.compile(re.escape(prefix) + pattern)
    found = {int(m.group(1)) for k in state if (m := rx.match(k))}
    return len(found) or None


def checkpoint_sizes(state: Mapping[str, Any], layout: Layout) -> dict[str, Any]:
    """The config values a P-MapNet state dict fixes (dotted keys: ``model.bev_channels``, ``mae.vit_dim``...),
    as far as its shapes tell them (what is absent is left out)."""
    shapes = {k: tuple(v.shape) for k, v in state.items() if hasattr(v, "shape")}
    sizes: dict[str, Any] = {}

    def dim(key: str, name: str, axis: int, offset: int = 0) -> None:
        shape = shapes.get(name)
        if shape is not None and len(shape) > axis:
            sizes[key] = int(shape[axis]) + offset

    def decoder(table: str, prefix: str) -> None:
        dim(f"{table}.decoder_width", f"{prefix}conv1.weight", 0)
        blocks = _count(prefix, shapes, r"layer1\.(\d+)\.")
        if blocks:
            sizes[f"{table}.decoder_blocks"] = blocks
        dim(f"{table}.n_classes", f"{prefix}up2.4.weight", 0, -1)
        dim(f"{table}.instance_dim", f"{prefix}up2_embedded.4.weight", 0)
        dim(f"{table}.n_direction", f"{prefix}up2_direction.4.weight", 0)

    if layout.has_sd:
        dim("model.bev_channels", "conv_bev.0.weight", 0)
        dim("model.sd_channels", "conv_osm.0.weight", 1)
        dim("model.sd_hidden", "conv_osm.0.weight", 0)
        dim("model.d_model", "input_proj.weight", 0)
        dim("model.ffn", "sdmap_crossattn.layers.0.linear1.weight", 0)
        layers = _count("", shapes, r"sdmap_crossattn\.layers\.(\d+)\.")
        if layers:
            sizes["model.layers"] = layers
        convs = sum(1 for k, s in shapes.items() if k.startswith("conv_bev.") and k.endswith(".weight") and len(s) == 4)
        if convs:
            sizes["model.downsample"] = 2**convs
        decoder("model", "bevencode.")
    if layout.mae_prefix is not None:
        mae = layout.mae_prefix
        dim("mae.vit_dim", f"{mae}map_patch_embed.proj.weight", 0)
        dim("mae.patch", f"{mae}map_patch_embed.proj.weight", 2)
        depth = _count(mae, shapes, r"blocks\.(\d+)\.")
        if depth:
            sizes["mae.depth"] = depth
        hidden, width = shapes.get(f"{mae}blocks.0.mlp.fc1.weight"), sizes.get("mae.vit_dim")
        if hidden and width:
            sizes["mae.mlp_ratio"] = hidden[0] / width
        if depth:
            sizes["mae.qkv_bias"] = f"{mae}blocks.0.attn.qkv.bias" in shapes
        decoder("mae", f"{mae}bev_head.")
    return sizes
