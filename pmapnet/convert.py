"""Import a checkpoint of the ORIGINAL P-MapNet (jike5/P-MapNet) as a pmapnet run: ``pmapnet import-checkpoint``
(:func:`import_checkpoint`).

P-MapNet saves ``model.state_dict()`` of its model wrapped in ``nn.DataParallel`` (train.py; every name
prefixed ``module.``, removed here when all names carry it). Three of its models are read:

- ``PMapNet_SD`` (model/pmapnet_sd.py; ``pmapnet_sd`` C+L and ``pmapnet_sd_cam``): the SD-prior model.
  It becomes an ``sd`` run (:class:`~pmapnet.models.PMapNet`, ``variant = "reference"``).
- ``PMapNet_HD`` (model/pmapnet_hd.py; ``pmapnet_hd``, ``_cam``, ``hd16`` / ``hd32``): ``PMapNet_SD``'s
  modules plus ``mae_head`` (model/utils/map_mae_head.py ``MapVisionTransformer``). It becomes a
  ``refine`` run (:class:`~pmapnet.models.RefinedPMapNet`: ``sd_model.*`` and ``mae.*``), or with
  ``kind="sd"`` its SD part only, or with ``kind="mae-pretrain"`` its MAE head only (so
  ``pmapnet train --refine RUN --init-sd SD_RUN`` fine-tunes both, as P-MapNet's ``modelf_map`` /
  ``modelf_mae``).
- its MAE pre-training model (``hdmapnet_pretrain``: ``MapVisionTransformer`` alone): an
  ``mae-pretrain`` run.

The kind defaults to the checkpoint's model (SD → ``sd``, HD → ``refine``, MAE alone → ``mae-pretrain``).

The mapping (P-MapNet name → ours) is the table of :class:`Rule` rows below: :data:`SD_MODEL`
(``PMapNet_SD`` → ``PMapNet``), :data:`MAE_HEAD` (``MapVisionTransformer`` → ``MapMAE``), both ending in
:data:`BEV_ENCODE` (``BevEncode`` → ``ReferenceDecoder``). ``{x}`` stands for one dotted segment,
``{x*}`` for one or more. Every tensor is copied as it is, except ``pos_embed``: timm's
(1, N + 1, D) table, of which P-MapNet's forward adds ``pos_embed[:, :-1]`` to the N tokens (so it is
the LAST row that goes unused, not the class token's first row); ours is (1, N, D) = that slice.

P-MapNet's sensor encoders are imported when ``model.bev_source`` has them, of the reference variant, in
P-MapNet's channel order (camera, then LiDAR: its post-BEV weights expect it): its LiDAR encoder
(``pp.*``, PointPillars, by :data:`POINT_PILLARS`) into a ``lidar`` part named last (``camera+lidar``,
``observed+lidar``), its camera branch (``camencode.*``, ``view_fusion.*``, by :data:`CAMERA_BRANCH`;
EfficientNet's classifier head, which it never runs, reported as unused) into a ``camera`` part named
first (``camera``, ``camera+lidar``). The view MLPs' shapes depend on the grid; P-MapNet's 60 m models
project onto a 2x-scaled camera grid, so their view weights fit a 120 x 60 m grid, not our 60 x 30 m
one (a one-line shape misfit). Otherwise the encoders are reported.

Not imported, and REPORTED (counted by prefix in the command's output and in ``run.json``), never
dropped silently: P-MapNet's camera encoder (``camencode.*``: EfficientNet-B0 + Up; ``view_fusion.*``:
the per-camera MLP view transformer; its IPM holds no tensors) when the BEV source has no ``camera``
part, its LiDAR encoder when it has no ``lidar`` part, and what
P-MapNet's forward never reads: timm's own ``patch_embed.*`` (the MAE uses ``map_patch_embed``), the
classifier ``head.*``, ``cls_token`` and the last ``pos_embed`` row; plus the part of a ``PMapNet_HD``
checkpoint that the chosen kind does not hold. Any other name is an error (not a P-MapNet checkpoint, or
another version of it).

The BEV source: P-MapNet's is its camera + LiDAR encoder; without a ``lidar`` part the run's
``model.bev_source`` is the configuration's when the configuration FILE sets it, else ``"cached"``: the
source through which P-MapNet's own fused BEV features (C+L: 192 channels; camera only: 64), computed
with P-MapNet's code and cached (:mod:`pmapnet.data.dataset`), reach the imported weights unchanged. A
source with parameters of its own (``observed``'s stem, a plug-in) keeps its seeded initialisation and
is reported as initialised fresh; every other key of our model must come from the checkpoint (an error
naming the first missing P-MapNet names otherwise). A :class:`~pmapnet.config.RunConfig` passed from
Python is taken as it is.

The configuration must describe P-MapNet's structure: ``model.fusion = "cross-attn"``,
``model.variant`` and ``mae.variant`` ``"reference"``, ``model.heads = 8`` and ``mae.heads = 12`` (fixed
in P-MapNet's code, not visible in the weights), and the grid (``data.range_m``, ``data.resolution``:
a P-MapNet checkpoint does not record it; its 60 m and 120 m models are 200 x 400 px). Sizes the weights
do fix (``model.bev_channels``, ``d_model``, ``layers``, ``mae.vit_dim``, ``depth``...) are checked
against them: a mismatch is one line naming the config keys to set and the checkpoint's values
(:func:`checkpoint_sizes`).

Verified against P-MapNet's code at commit b8b4cf2295ee75826046eef9cfa12b107fb43619 (the one
../shared/MODEL_REFERENCE.md describes), how: ``fixtures/pmapnet/make_pmapnet_keys.py`` instantiates
P-MapNet's OWN classes (``get_model`` of its model/__init__.py, with torchvision's resnet18, timm 0.9.12,
efficientnet_pytorch) and writes their ``state_dict()`` names, shapes and dtypes to
``fixtures/pmapnet/*.json``; tests/test_pmapnet_convert.py checks on those lists that every key of our
reference model receives exactly one P-MapNet key of the same shape and that nothing else is left
unreported: ``pmapnet_sd`` (C+L, 702 keys): 220 mapped, 11,628,505 parameters (P-MapNet's post-BEV
count), camera encoder 396 keys and LiDAR 86 keys reported; ``pmapnet_sd_cam`` (616 keys): 220 mapped,
8,465,369 parameters; ``pmapnet_hd`` (1,016 keys): 529 mapped (the MAE's 115,739,705 parameters), 5
unused keys reported with the last ``pos_embed`` row (967,912 values, as MODEL_REFERENCE.md counts
them). On seeded random tensors at those shapes it checks that each table row carries the tensor of the
right key (value equality) and that the imported runs evaluate with ``pmapnet eval``. That the two
models compute the same function from the same tensors was RUN once (``fixtures/pmapnet/compare_forward.py``,
by hand: it needs P-MapNet's code): P-MapNet's ``PMapNet_HD`` (C+L, ``vit_base_patch8``) on a 40 x 80 px
canvas with seeded random weights, its forward after the BEV map copied from ``PMapNet_HD.forward``, CPU,
batch 2, against the imported ``refine`` run's ``forward_post_bev`` and MAE: all six heads (S and S+H)
agree to 9e-7 of their largest value (float32 rounding). Only the camera / LiDAR encoders, which are not
imported, were not run (P-MapNet's need CUDA and sensor inputs).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from sdprior.errors import SdpriorError, first_line
from sdprior.grid import EgoGrid
from sdprior.store import file_sha256

from . import registry
from .config import RunConfig, load_config, read_toml
from .convert_mapping import (  # noqa: F401  (re-exported: the mapping is part of this module's API)
    CAMERA_BRANCH,
    IMPORT_KINDS,
    MAE_HEAD,
    POINT_PILLARS,
    SD_MODEL,
    SD_PREFIXES,
    Layout,
    Part,
    Rule,
    camera_prefix,
    checkpoint_sizes,
    default_kind,
    detect,
    lidar_prefix,
    tables,
)
from .errors import ConfigError, PMapNetError, RunError
from .runs.checkpoint import CHECKPOINT_FORMAT, checkpoint_payload, software_versions, write_checkpoint
from .runs.kinds import KINDS
from .runs.layout import CHECKPOINT, check_new_run_dir, write_run_config, write_run_info

# -- the plan: what goes where, on shapes ------------------------------------------------------------------------


@dataclass
class PartCount:
    """A part of the checkpoint (or of our model) that was not imported, counted."""

    name: str
    what: str
    prefixes: list[str]
    keys: int = 0
    values: int = 0

    def line(self, verb: str) -> str:
        names = ", ".join(p + "*" if p.endswith(".") else p for p in self.prefixes)
        return f"{verb}: {self.name} ({names}): {self.keys} keys, {self.values:,} values; {self.what}"

    def to_dict(self) -> dict[str, Any]:
        return {"part": self.name, "prefixes": self.prefixes, "keys": self.keys, "values": self.values}


@dataclass
class Plan:
    """What an import does: ``pairs`` (our name → (P-MapNet's name, transform)), the parts of the
    checkpoint not imported, our keys initialised fresh, and the counts."""

    pairs: dict[str, tuple[str, str]]
    not_imported: list[PartCount]
    fresh: list[PartCount]
    source_keys: int
    mapped_values: int = 0

    @property
    def mapped_keys(self) -> int:
        return len(self.pairs)


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


def _shape(shape: tuple[int, ...], transform: str) -> tuple[int, ...]:
    if transform == "drop-last-token":
        return (shape[0], shape[1] - 1, *shape[2:]) if len(shape) >= 2 else shape
    if transform == "swap-xy" and len(shape) == 4:
        return (shape[0], shape[1], shape[3], shape[2])
    return shape


def _apply(tensor: torch.Tensor, transform: str) -> torch.Tensor:
    if transform == "drop-last-token":
        return tensor[:, :-1]
    if transform == "swap-xy" and tensor.ndim == 4:
        return tensor.transpose(2, 3).contiguous()
    return tensor


def _names(names: list[str], limit: int = 3) -> str:
    more = f" (and {len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def plan(
    source_shapes: Mapping[str, tuple[int, ...]],
    target_shapes: Mapping[str, tuple[int, ...]],
    rules: tuple[Rule, ...],
    parts: tuple[Part, ...],
    fresh_prefixes: tuple[str, ...] = (),
    source: str = "checkpoint",
    sizes: Mapping[str, Any] | None = None,
    config: Mapping[str, Any] | None = None,
) -> Plan:
    """Map P-MapNet's names and shapes onto ours (no tensors are touched).

    Every source name is mapped by exactly one rule or belongs to a ``part`` (else: RunError, not a
    P-MapNet state dict of this version); every target name is mapped, or starts with one of
    ``fresh_prefixes``; shapes agree after the rule's transform. A mismatch is one line: when the
    checkpoint's ``sizes`` (:func:`checkpoint_sizes`) differ from the ``config`` values (dotted keys),
    a ConfigError naming those keys and the checkpoint's values, else a RunError naming the first keys.
    """

    def misfit(detail: str) -> PMapNetError:
        differ = [k for k, v in (sizes or {}).items() if config is not None and k in config and config[k] != v]
        if differ:
            shown = ", ".join(f"{k} = {sizes[k]!r} (the configuration: {config[k]!r})" for k in differ[:4])  # type: ignore[index]
            more = f" and {len(differ) - 4} more" if len(differ) > 4 else ""
            return ConfigError(
                f"{source} does not fit this configuration: the checkpoint has {shown}{more}; set these in the "
                f"configuration ({detail})",
                key=differ[0],
            )
        return RunError(f"{source} does not fit this configuration: {detail}")

    pairs: dict[str, tuple[str, str]] = {}
    counts = [PartCount(p.name, p.what, []) for p in parts]
    unknown: list[str] = []
    no_target: list[str] = []
    wrong: list[str] = []
    mapped_values = 0
    for name, shape in source_shapes.items():
        part = next((i for i, p in enumerate(parts) if p.holds(name)), None)
        if part is not None:
            c = counts[part]
            prefix = next(p for p in parts[part].prefixes if (name.startswith(p) if p.endswith(".") else name == p))
            if prefix not in c.prefixes:
                c.prefixes.append(prefix)
            c.keys += 1
            c.values += _numel(shape)
            continue
        matches = [(r, t) for r in rules if (t := r.to_target(name)) is not None]
        if not matches:
            unknown.append(name)
            continue
        rule, target = matches[0]
        if target not in target_shapes:
            no_target.append(f"{name} (ours: {target})")
            continue
        want, got = tuple(target_shapes[target]), _shape(tuple(shape), rule.transform)
        if want != got:
            wrong.append(f"{name} is {got}, ours {target} {want}")
            continue
        if target in pairs:
            raise RunError(f"{source}: {pairs[target][0]} and {name} both map to {target}")
        pairs[target] = (name, rule.transform)
        mapped_values += _numel(got)
        if rule.transform == "drop-last-token" and counts:
            unused = next((c for c in counts if c.name == "unused"), None)
            if unused is not None:
                unused.values += _numel(tuple(shape)) - _numel(got)
    if unknown:
        raise RunError(
            f"{source} holds {len(unknown)} keys that P-MapNet's models do not have: {_names(unknown)}; it is not a "
            "P-MapNet checkpoint of jike5/P-MapNet's code"
        )
    missing = [t for t in target_shapes if t not in pairs and not t.startswith(fresh_prefixes)]
    if no_target:
        raise misfit(f"{len(no_target)} of its keys have no place in this model: {_names(no_target, 2)}")
    if wrong:
        raise misfit(f"{len(wrong)} shapes differ: {_names(wrong, 2)}")
    if missing:
        theirs = []
        for t in missing:
            back = next((s for r in rules if (s := r.to_source(t)) is not None), None)
            theirs.append(back or t)
        raise misfit(f"it lacks {len(missing)} keys that this model needs: {_names(theirs)}")
    fresh: list[PartCount] = []
    for prefix in fresh_prefixes:
        keys = [t for t in target_shapes if t.startswith(prefix)]
        if keys:
            values = sum(_numel(tuple(target_shapes[t])) for t in keys)
            what = "not in P-MapNet's checkpoint (the configuration's BEV source): seeded initialisation"
            fresh.append(PartCount("BEV source", what, [prefix], len(keys), values))
    return Plan(pairs, [c for c in counts if c.keys], fresh, len(source_shapes), mapped_values)


# -- reading a P-MapNet checkpoint ------------------------------------------------------------------------------


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], bool]:
    """The state dict saved in ``path`` (on the CPU) and whether it was saved from ``nn.DataParallel``
    (``module.`` removed); one-line RunError when it is not a state dict."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"checkpoint not found: {path}" if not path.exists() else f"{path} is not a file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged or foreign file
        raise RunError(
            f"{path} is not a readable state dict ({type(exc).__name__}: {first_line(exc)[:120]}); P-MapNet saves "
            "torch.save(model.state_dict())"
        ) from None
    if not isinstance(state, Mapping):
        raise RunError(f"{path} holds a {type(state).__name__}, not a state dict (a mapping of names to tensors)")
    if state.get("format") == CHECKPOINT_FORMAT:
        raise RunError(f"{path} is a pmapnet checkpoint already; use it (or its run directory) as it is")
    if not state:
        raise RunError(f"{path} is an empty state dict")
    bad = next(((k, v) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)), None)
    if bad is not None:
        raise RunError(
            f"{path} is not a state dict: the value of {bad[0]!r} is not a tensor ({type(bad[1]).__name__}); "
            "P-MapNet saves model.state_dict() alone"
        )
    parallel = all(k.startswith("module.") for k in state)
    if parallel:
        state = {k[len("module.") :]: v for k, v in state.items()}
    return dict(state), parallel


# -- the import ---------------------------------------------------------------------------------------------------


@dataclass
class ImportResult:
    """What :func:`import_checkpoint` wrote: the run directory, its kind, the P-MapNet model it came from,
    the plan (counts, parts not imported, fresh keys) and the run's configuration."""

    run_dir: Path
    kind: str
    model: str
    plan: Plan
    config: RunConfig
    info: dict[str, Any] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """The command's output: one line per part not imported or initialised fresh, then a summary."""
        out = [c.line("not imported") for c in self.plan.not_imported]
        out += [c.line("initialised fresh") for c in self.plan.fresh]
        p = self.plan
        bev = self.config.model.bev_source if self.kind != "mae-pretrain" else None
        source = f"; model.bev_source = {bev!r}" if bev is not None else ""
        out.append(
            f"{self.run_dir}: {self.kind!r} run imported from P-MapNet's {self.model}: {p.mapped_keys} of "
            f"{p.source_keys} keys mapped ({p.mapped_values:,} values){source}; evaluate it with "
            f"'pmapnet eval --run {self.run_dir} --cache CACHE'"
        )
        return out


REQUIRED: dict[str, tuple[tuple[str, Any, str], ...]] = {
    "sd": (
        ("model.fusion", "cross-attn", "P-MapNet's SD fusion"),
        ("model.variant", "reference", "P-MapNet's structure"),
        ("model.heads", 8, "P-MapNet's SDMapCrossAttn has nhead = 8; the weights do not record it"),
    ),
    "mae-pretrain": (
        ("mae.variant", "reference", "P-MapNet's structure"),
        ("mae.heads", 12, "P-MapNet's vit_base_patch8/16/32 have num_heads = 12; the weights do not record it"),
    ),
}
REQUIRED["refine"] = REQUIRED["sd"] + REQUIRED["mae-pretrain"]


def _resolve_config(config: RunConfig | str | Path | None) -> RunConfig:
    """The configuration: a RunConfig as it is; a TOML file (or none) with ``model.bev_source`` =
    ``"cached"`` unless the file sets it."""
    if isinstance(config, RunConfig):
        return config
    if config is None:
        return RunConfig().override({"model.bev_source": "cached"}, "import")
    cfg = load_config(config)
    if "bev_source" not in (read_toml(config).get("model") or {}):
        cfg = cfg.override({"model.bev_source": "cached"}, str(config))
    return cfg


def _fresh_prefixes(kind: str, bev_source: str, imported: tuple[str | None, ...]) -> tuple[str, ...]:
    """The BEV-source keys a P-MapNet checkpoint does not hold (seeded initialisation): all of the BEV
    source, except its parts whose prefixes are ``imported`` (the LiDAR and camera encoders)."""
    if kind == "mae-pretrain":
        return ()
    within = "sd_model." if kind == "refine" else ""
    if "bev_source." in imported:  # a single source, imported whole
        return ()
    if not any(imported):
        return (within + "bev_source.",)
    n = len(registry.bev_parts(bev_source))
    return tuple(f"{within}bev_source.parts.{k}." for k in range(n) if f"bev_source.parts.{k}." not in imported)


def _check_config(cfg: RunConfig, kind: str, lidar: bool = False, camera: bool = False) -> EgoGrid:
    required = REQUIRED[kind]
    if camera:
        variant = cfg.model.camera.variant or cfg.model.variant
        if variant != "reference":
            raise ConfigError(
                f"model.camera.variant is {variant!r}; P-MapNet's camera weights need the 'reference' variant",
                key="model.camera.variant",
            )
    if lidar:
        required += (
            ("model.lidar.width", 64, "P-MapNet's PointPillarEncoder: PointNet 15 -> 64"),
            ("model.lidar.z_range_m", [-10.0, 10.0], "P-MapNet's zbound [-10, 10, 20]: one z cell"),
        )
        variant = cfg.model.lidar.variant or cfg.model.variant
        if variant != "reference":
            raise ConfigError(
                f"model.lidar.variant is {variant!r}; P-MapNet's PointPillars weights need the 'reference' variant",
                key="model.lidar.variant",
            )
    for key, value, why in required:
        have = cfg.leaves()[key]
        if have != value:
            raise ConfigError(f"{key} is {have!r}; a P-MapNet checkpoint needs {key} = {value!r} ({why})", key=key)
    if cfg.data.range_m is None or cfg.data.resolution is None:
        key = "data.range_m" if cfg.data.range_m is None else "data.resolution"
        raise ConfigError(
            f"{key} is not set: a P-MapNet checkpoint does not record its grid; set data.range_m and "
            "data.resolution (P-MapNet's 120 m models: [120.0, 60.0] and 0.3)",
            key=key,
        )
    try:
        return EgoGrid.make(cfg.data.range_m, cfg.data.resolution)
    except SdpriorError as exc:
        raise ConfigError(
            f"the grid of data.range_m and data.resolution: {first_line(exc)}", key="data.range_m"
        ) from None


def import_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    config: RunConfig | str | Path | None = None,
    kind: str | None = None,
    log: Callable[[str], None] | None = None,
) -> ImportResult:
    """Write the run directory ``out`` (``config.toml``, ``run.json``, ``checkpoint.pt``: weights only) of
    the P-MapNet checkpoint ``checkpoint`` (see the module docstring), a run of ``kind`` (``sd``,
    ``refine``, ``mae-pretrain``; default: the checkpoint's model's) with the configuration ``config``
    (a RunConfig, or a TOML file: its tables as in ``pmapnet train``; [model] / [mae] must describe the
    checkpoint's model and [data] its grid). ``out`` is written atomically: a failure leaves nothing.
    ``log`` gets the output lines. One-line :class:`~pmapnet.errors.PMapNetError` for every misfit."""
    checkpoint, out = Path(checkpoint), Path(out)
    if kind is not None and kind not in IMPORT_KINDS:
        raise ConfigError(f"kind: unknown value {kind!r}; use one of: {', '.join(IMPORT_KINDS)}", key="kind")
    _check_out(out)
    cfg = _resolve_config(config)
    state, parallel = read_state_dict(checkpoint)
    layout = detect(state, str(checkpoint))
    kind = kind or default_kind(layout)
    lidar_at = lidar_prefix(cfg.model.bev_source) if kind != "mae-pretrain" else None
    camera_at = camera_prefix(cfg.model.bev_source) if kind != "mae-pretrain" else None
    rules, parts = tables(kind, layout, str(checkpoint), lidar_at, camera_at)
    if kind == "refine" and not cfg.refine.mae_run:  # the MAE's weights come from this checkpoint
        cfg = cfg.override({"refine.mae_run": os.path.abspath(checkpoint)}, "import")
    elif kind != "refine" and cfg.refine.enabled:
        raise ConfigError(
            f"refine.mae_run is set: the configuration describes a 'refine' run, not an {kind!r} run (drop [refine])",
            key="refine.mae_run",
        )
    grid = _check_config(cfg, kind, lidar_at is not None, camera_at is not None)
    inputs: dict[str, Any] = {}
    if kind != "mae-pretrain" and registry.is_plugin(cfg.model.bev_source):
        from .models.bev import bev_source_class

        file = registry.source_file(bev_source_class(cfg.model.bev_source))
        inputs["bev_source"] = {"class": cfg.model.bev_source, "file": file}
    model = KINDS[kind].build(cfg, grid)
    target = model.state_dict()
    fresh = _fresh_prefixes(kind, cfg.model.bev_source, (lidar_at, camera_at))
    tables_used = {"sd": ("model.",), "refine": ("model.", "mae."), "mae-pretrain": ("mae.",)}[kind]
    sizes = {k: v for k, v in checkpoint_sizes(state, layout).items() if k.startswith(tables_used)}
    result_plan = plan(
        {k: tuple(v.shape) for k, v in state.items()},
        {k: tuple(v.shape) for k, v in target.items()},
        rules,
        parts,
        fresh,
        str(checkpoint),
        sizes,
        cfg.leaves(),
    )
    mapped = {ours: _apply(state[theirs], transform) for ours, (theirs, transform) in result_plan.pairs.items()}
    missing, unexpected = model.load_state_dict(mapped, strict=False)
    if unexpected or any(not k.startswith(fresh) for k in missing):  # plan() made sure of this
        raise RunError(f"{checkpoint}: internal mapping error ({_names(list(unexpected) + list(missing))})")
    del state, mapped

    info: dict[str, Any] = {
        "path": os.path.abspath(checkpoint),
        "sha256": file_sha256(checkpoint),
        "model": layout.model,
        "data_parallel": parallel,
        "keys": result_plan.source_keys,
        "mapped_keys": result_plan.mapped_keys,
        "mapped_values": result_plan.mapped_values,
        "not_imported": [c.to_dict() for c in result_plan.not_imported],
        "fresh": [c.to_dict() for c in result_plan.fresh],
        "sizes": sizes,
    }
    inputs = {"imported": info, **inputs}
    _write_run(out, cfg, kind, model, inputs)
    result = ImportResult(out, kind, layout.model, result_plan, cfg, info)
    for line in result.lines():
        (log or (lambda _: None))(line)
    return result


def _check_out(out: Path) -> None:
    """An import writes a new run directory: ``out`` absent or an empty directory."""
    check_new_run_dir(out)
    if out.is_dir() and any(out.iterdir()):
        raise RunError(f"run directory {out} is not empty; choose another output directory")


def _write_run(out: Path, cfg: RunConfig, kind: str, model: torch.nn.Module, inputs: dict[str, Any]) -> None:
    """The run directory, built beside ``out`` and renamed into place (an empty ``out`` is replaced)."""
    parent = out.parent if str(out.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        write_run_config(tmp, cfg, kind, KINDS[kind].sections)
        write_run_info(tmp, kind, inputs, 1, cfg.train.batch_size, software_versions())
        write_checkpoint(tmp / CHECKPOINT, checkpoint_payload(model, kind, cfg))
        _check_out(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
