"""``pmapnet export``: a trained run's model as a deployable program with plain tensor inputs and outputs.

Formats (``format``): ``torch-export`` — a :func:`torch.export.export` program saved with
:func:`torch.export.save` (``FILE.pt2``; run it with ``torch.export.load(FILE).module()(*inputs)``) — and
``onnx`` — the same program converted by :func:`torch.onnx.export` (``dynamo=True``, the exporter of
torch 2.x; ``FILE.onnx``, weights inside the file), which needs the optional packages ``onnx``,
``onnxscript`` and ``onnxruntime`` (``pip install 'sdprior[export]'``). A JSON sidecar ``FILE.json`` (the
program's name plus ``.json``, e.g. ``model.pt2.json``) records the signature, the run, its step, the
grid, the versions and the check below. Both files are written together, atomically, or not at all.

Signature. Inputs, all float32 of a FIXED batch B (``batch_size``), NCHW contiguous, (H, W) =
the run's grid, in this order:

==================  ======================  ==========================================================
BEV source          inputs                  the first input
==================  ======================  ==========================================================
``cached``          ``bev``, ``sd``         (B, C, H, W): the BEV features, as the cache's ``bev/`` holds
``observed``        ``observation``, ``sd`` (B, 3|4, H, W) in [0, 1]: the class raster (divider,
                                            ped_crossing, boundary [, visibility]) that the run's conv
                                            stem lifts to the BEV map (see below)
``sd-only``         ``sd``                  — (the learned constant BEV map is inside the program)
a sensor / plug-in  ``bev``, ``sd``         (B, C, H, W): the source's output (it is not exported):
                                            ``lidar``, ``camera``, combinations, plug-ins
==================  ======================  ==========================================================

``sd`` is the SD raster (B, C_sd, H, W) as the cache holds it (the run's ``model.sd_channels``); a run
with fusion ``none`` reads none and its program has no ``sd`` input (``sd-only`` with ``none`` has no
input at all and is refused). Outputs, a tuple in this order: ``seg`` (B, 4, H, W) segmentation logits
(background, divider, ped_crossing, boundary; soft-max + arg-max give ``pmapnet predict``'s result),
``embedding`` (B, instance_dim, H, W), ``direction`` (B, n_direction, H, W) logits. A ``refine`` run
(S+H) gives the refined ``seg``, ``embedding``, ``direction`` first, then the SD branch's (S)
``sd_seg``, ``sd_embedding``, ``sd_direction``. An ``mae-pretrain`` run is refused (its model masks
ground truth: a training-time task; export the refine run that uses it).

The ``observed`` source is a SIMULATION of perception from the ground truth and the sample index, a
training-time stand-in: it is not exported. The program starts at what follows it, the run's learned
conv stem, so a deployment feeds its own perception's class raster (``observation``). A plug-in BEV
source reads batch keys this module cannot know: its program starts after it (``bev``); the sidecar's
``bev_source.included`` says which.

The check: before anything is written, the program is saved, loaded again from that file (``onnx``:
run by onnxruntime on the CPU) and run on a seeded synthetic batch (``bev`` N(0, 1), ``sd`` and
``observation`` U[0, 1)); its outputs are compared with the run's own model (``forward(batch)``, eval
mode, no autograd; for ``observed`` with the simulation replaced by the given observation) on the same
batch. When the largest absolute difference of an output exceeds :data:`TOLERANCE` × max(1, the
output's largest |value|) the export is refused (:class:`~pmapnet.errors.ExportError`); the differences
are in the sidecar (``check``). On CUDA both sides run with TF32 off during the check. The program is
float32 whatever ``train.amp`` says (no autocast); it runs on the device it was exported on
(``device``; ONNX files run anywhere).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import logging
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from sdprior.atomicio import AtomicOutputs, check_outputs
from sdprior.errors import first_line

from . import registry
from ._version import __version__
from .errors import ConfigError, ExportError
from .evaluate import LoadedRun, load_run
from .models.bev import CachedBEV, SDOnlyBEV, SimulatedObservation
from .models.heads import HEAD_KEYS

#: the program formats, and the name ending each is written with
FORMATS: dict[str, str] = {"torch-export": ".pt2", "onnx": ".onnx"}
#: the check's bound on the largest absolute difference, relative to max(1, the output's largest |value|)
TOLERANCE = 1e-4
#: what ``format = "onnx"`` imports (the optional extra ``export``)
ONNX_PACKAGES = ("onnx", "onnxscript", "onnxruntime")
EXPORT_HINT = "pip install 'sdprior[export]'"
#: the run kinds that can be exported
EXPORTABLE = ("sd", "refine")

_DESCRIPTIONS = {
    "bev": "BEV feature map (the BEV source's output)",
    "observation": "observed class raster in [0, 1] (divider, ped_crossing, boundary[, visibility]), lifted by the run's conv stem",
    "sd": "SD-map raster, as the cache holds it",
    "seg": "segmentation logits (background, divider, ped_crossing, boundary)",
    "embedding": "instance embedding",
    "direction": "direction logits (36 bins of 10 degrees + none)",
}


# -- the exported modules --------------------------------------------------------------------------------


class ExportModule(nn.Module):
    """A run model (``PMapNet`` or ``RefinedPMapNet``, eval mode) as a function of plain tensors.

    ``front``: what the first input is — ``"bev"`` (the BEV map: a ``cached`` source, or a plug-in's
    output), ``"observation"`` (the ``observed`` source's class raster, lifted by its stem) or ``""``
    (``sd-only``: no BEV input). The subclasses fix ``forward``'s parameter names (the program's input
    names); :func:`export_module` picks one.
    """

    def __init__(self, model: nn.Module, front: str) -> None:
        super().__init__()
        self.model = model
        self.front = front
        self.refined = hasattr(model, "sd_model")

    @property
    def sd_model(self) -> Any:
        """The SD model (``PMapNet``): the run model itself, or a refine run's SD branch."""
        return self.model.sd_model if self.refined else self.model

    @property
    def output_names(self) -> tuple[str, ...]:
        names = tuple(HEAD_KEYS)
        return names + tuple(f"sd_{k}" for k in HEAD_KEYS) if self.refined else names

    def bev_map(self, x: Tensor | None, sd: Tensor | None) -> Tensor:
        source = self.sd_model.bev_source
        if self.front == "observation":
            return source.lift(x)
        if self.front == "":
            return source({"sd": sd})  # sd-only: the constant map, expanded to the batch
        if isinstance(source, CachedBEV):
            return source({"bev": x})
        return x  # type: ignore[return-value]  # a plug-in's output, given

    def outputs(self, x: Tensor | None, sd: Tensor | None) -> tuple[Tensor, ...]:
        s = self.sd_model.forward_post_bev(self.bev_map(x, sd), sd)
        heads = tuple(s[k] for k in HEAD_KEYS)
        if not self.refined:
            return heads
        refined = self.model.mae(self.model.mae_input(s["seg"]))  # type: ignore[operator]
        return tuple(refined[k] for k in HEAD_KEYS) + heads


class _BEVAndSD(ExportModule):
    def forward(self, bev: Tensor, sd: Tensor) -> tuple[Tensor, ...]:
        return self.outputs(bev, sd)


class _BEV(ExportModule):
    def forward(self, bev: Tensor) -> tuple[Tensor, ...]:
        return self.outputs(bev, None)


class _ObservationAndSD(ExportModule):
    def forward(self, observation: Tensor, sd: Tensor) -> tuple[Tensor, ...]:
        return self.outputs(observation, sd)


class _Observation(ExportModule):
    def forward(self, observation: Tensor) -> tuple[Tensor, ...]:
        return self.outputs(observation, None)


class _SD(ExportModule):
    def forward(self, sd: Tensor) -> tuple[Tensor, ...]:
        return self.outputs(None, sd)


@dataclass
class Signature:
    """A program's inputs and outputs: (name, shape) each, float32, in call order."""

    inputs: list[tuple[str, tuple[int, ...]]]
    outputs: list[tuple[str, tuple[int, ...]]]
    #: the BEV source (config name), whether the program contains it, and what it starts from
    bev_source: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        def specs(items: list[tuple[str, tuple[int, ...]]]) -> list[dict[str, Any]]:
            return [
                {
                    "name": n,
                    "shape": list(s),
                    "dtype": "float32",
                    "description": _DESCRIPTIONS.get(n.removeprefix("sd_")),
                }
                for n, s in items
            ]

        return {"inputs": specs(self.inputs), "outputs": specs(self.outputs)}


def export_module(model: nn.Module, batch_size: int = 1) -> tuple[ExportModule, Signature]:
    """The plain-tensor module of a run model (``sd`` or ``refine`` kind, eval mode) and its signature at
    batch ``batch_size`` (see the module docstring); :class:`~pmapnet.errors.ExportError` when it has none."""
    sd_model: Any = getattr(model, "sd_model", model)
    source = sd_model.bev_source
    cfg = sd_model.cfg
    uses_sd = bool(sd_model.uses_sd)
    if uses_sd and getattr(cfg, "sd_input", "raster") != "raster":
        raise ExportError(
            f"the run reads the SD map as polyline tokens (model.sd_input {cfg.sd_input!r}); export takes the SD "
            "raster only (a run with model.sd_input 'raster' exports)"
        )
    h, w = sd_model.grid.shape
    b = int(batch_size)
    name = cfg.bev_source
    if isinstance(source, SimulatedObservation):
        front, channels = "observation", cfg.observed.n_channels
        note = (
            "the observed source's simulation of perception from the ground truth is a training-time stand-in "
            "and is not exported: the program starts at the run's conv stem, which lifts 'observation'"
        )
    elif isinstance(source, SDOnlyBEV):
        front, channels = "", 0
        note = "the learned constant BEV map is part of the program"
        if not uses_sd:
            raise ExportError(
                "this run (BEV source 'sd-only', fusion 'none') reads no input at all (its prediction is a "
                "constant): there is nothing to export"
            )
    elif isinstance(source, CachedBEV):
        front, channels = "bev", cfg.bev_channels
        note = "the program reads the cached BEV features"
    else:
        front, channels = "bev", cfg.bev_channels
        plugins = registry.plugin_parts(name)
        what = "plug-in BEV source" if plugins and len(registry.bev_parts(name)) == 1 else "BEV source"
        note = (
            f"the {what} {name} is not exported (a sensor encoder's variable-size inputs, points or images, or a "
            "plug-in's own batch keys): the program starts at its output 'bev'"
        )
    cls = {
        ("bev", True): _BEVAndSD,
        ("bev", False): _BEV,
        ("observation", True): _ObservationAndSD,
        ("observation", False): _Observation,
        ("", True): _SD,
    }[(front, uses_sd)]
    module = cls(model, front).eval()
    inputs: list[tuple[str, tuple[int, ...]]] = ([(front, (b, channels, h, w))] if front else []) + (
        [("sd", (b, cfg.sd_channels, h, w))] if uses_sd else []
    )
    widths = {"seg": cfg.seg_channels, "embedding": cfg.instance_dim, "direction": cfg.n_direction}
    outputs: list[tuple[str, tuple[int, ...]]] = [
        (n, (b, widths[n.removeprefix("sd_")], h, w)) for n in module.output_names
    ]
    included = front != "bev" or isinstance(source, CachedBEV)
    starts = front or "the learned constant map"
    return module, Signature(inputs, outputs, {"name": name, "included": included, "input": starts, "note": note})


def synthetic_inputs(signature: Signature, device: torch.device, seed: int = 0) -> tuple[Tensor, ...]:
    """The check's seeded batch: ``bev`` N(0, 1), ``sd`` and ``observation`` U[0, 1), float32 on ``device``."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for name, shape in signature.inputs:
        x = torch.randn(shape, generator=gen) if name == "bev" else torch.rand(shape, generator=gen)
        out.append(x.to(device))
    return tuple(out)


@contextlib.contextmanager
def _observation_given(source: nn.Module) -> Iterator[None]:
    """The ``observed`` source's simulation replaced by ``batch["observation"]`` (restored after)."""
    source.simulate = lambda batch: batch["observation"]  # type: ignore[assignment]
    try:
        yield
    finally:
        del source.simulate


@contextlib.contextmanager
def _bev_given(source: nn.Module) -> Iterator[None]:
    """A plug-in source replaced by ``batch["bev"]`` (restored after)."""
    source.forward_with_extras = lambda batch: (batch["bev"], {})  # type: ignore[assignment]
    try:
        yield
    finally:
        del source.forward_with_extras


def model_outputs(module: ExportModule, signature: Signature, inputs: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """The run model's own ``forward(batch)`` on the program's inputs, as the program's output tuple."""
    batch = {name: x for (name, _), x in zip(signature.inputs, inputs)}
    batch["index"] = torch.arange(inputs[0].shape[0], device=inputs[0].device)
    source = module.sd_model.bev_source
    if module.front == "observation":
        replaced: contextlib.AbstractContextManager = _observation_given(source)
    elif module.front == "bev" and not isinstance(source, CachedBEV):
        replaced = _bev_given(source)
    else:
        replaced = contextlib.nullcontext()
    with replaced, torch.no_grad():
        out = module.model(batch)
    return tuple(out[name] for name in module.output_names)


# -- export ----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """The exporters' own warnings and log lines (torchvision absent, constant folding...) are not shown."""
    names = ("torch.export", "torch._export", "torch.onnx", "torch._dynamo", "onnxscript", "onnx_ir")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


@contextlib.contextmanager
def _full_float32(device: torch.device) -> Iterator[None]:
    """TF32 off on CUDA (convolutions and matmuls in IEEE float32) for the check; nothing on the CPU."""
    if device.type != "cuda":
        yield
        return
    conv = getattr(torch.backends.cudnn, "conv", None)
    if conv is not None and hasattr(conv, "fp32_precision"):  # torch >= 2.9
        settings: list[tuple[Any, str, Any]] = [(conv, "fp32_precision", "ieee")]
        settings.append((torch.backends.cuda.matmul, "fp32_precision", "ieee"))
    else:
        settings = [(torch.backends.cudnn, "allow_tf32", False), (torch.backends.cuda.matmul, "allow_tf32", False)]
    previous = [getattr(obj, name) for obj, name, _ in settings]
    try:
        for obj, name, value in settings:
            setattr(obj, name, value)
        yield
    finally:
        for (obj, name, _), value in zip(settings, previous):
            setattr(obj, name, value)


def _trace(module: ExportModule, inputs: tuple[Tensor, ...]) -> torch.export.ExportedProgram:
    try:
        with _quiet(), torch.no_grad():
            return torch.export.export(module, inputs)
    except Exception as exc:
        raise ExportError(
            f"torch.export cannot export this model: {type(exc).__name__}: {first_line(exc)[:240]}"
        ) from None


def _compare(names: tuple[str, ...], expected: tuple[Tensor, ...], got: tuple[Any, ...], what: str) -> dict[str, float]:
    """Largest absolute difference per output; ExportError when one exceeds the tolerance."""
    if len(got) != len(expected):
        raise ExportError(f"the {what} returns {len(got)} outputs; the model {len(expected)}")
    diffs: dict[str, float] = {}
    for name, e, g in zip(names, expected, got):
        g = torch.as_tensor(g).to(e.device, torch.float32)
        if tuple(g.shape) != tuple(e.shape):
            raise ExportError(f"the {what}'s {name} is {tuple(g.shape)}; the model's {tuple(e.shape)}")
        diff = float((g - e.float()).abs().max()) if e.numel() else 0.0
        bound = TOLERANCE * max(1.0, float(e.abs().max()) if e.numel() else 0.0)
        if not diff <= bound:  # also NaN
            raise ExportError(
                f"the {what} does not reproduce the model: {name} differs by up to {diff:.3g} (tolerance {bound:.3g}); "
                "nothing was written"
            )
        diffs[name] = diff
    return diffs


def export_run(
    run_dir: str | Path,
    out: str | Path,
    *,
    format: str = "torch-export",
    batch_size: int = 1,
    device: str = "cpu",
) -> dict[str, Any]:
    """Export the model of ``run_dir`` (kind ``sd`` or ``refine``) to ``out`` (``.pt2`` / ``.onnx``) and its
    sidecar ``out + ".json"``, after the check (module docstring); returns the sidecar object."""
    if format not in FORMATS:
        raise ConfigError(f"format: unknown value {format!r}; use one of: {', '.join(FORMATS)}", key="format")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size must be an integer >= 1; got {batch_size!r}", key="batch_size")
    if format == "onnx":
        missing = [p for p in ONNX_PACKAGES if importlib.util.find_spec(p) is None]
        if missing:
            raise ExportError(
                f"format 'onnx' needs the optional packages {', '.join(ONNX_PACKAGES)} (missing: {', '.join(missing)}): "
                f"{EXPORT_HINT}"
            )
    out = Path(out)
    sidecar = out.with_name(out.name + ".json")
    label = "a torch-export program" if format == "torch-export" else "an ONNX model"
    check_outputs({label: (out, (FORMATS[format],)), "its JSON sidecar": (sidecar, (".json",))})
    hint = " (an MAE pre-training run is a training-time task: export the refine run that uses it)"
    run = load_run(run_dir, device, kinds=EXPORTABLE, command="export", hint=hint)
    module, signature = export_module(run.model, batch_size)
    inputs = synthetic_inputs(signature, run.device)
    with _full_float32(run.device):
        expected = model_outputs(module, signature, inputs)
    start = time.perf_counter()
    program = _trace(module, inputs)
    onnx_program = _to_onnx(program, module, signature, inputs) if format == "onnx" else None
    seconds = time.perf_counter() - start
    with AtomicOutputs([out, sidecar]) as staged:
        if onnx_program is None:
            _save_pt2(program, staged[out])
            got, what = _run_pt2(staged[out], inputs, run.device), "exported program"
        else:
            _save_onnx(onnx_program, staged[out])
            got, what = _run_onnx(staged[out], signature, inputs), "ONNX model (onnxruntime, CPU)"
        diffs = _compare(module.output_names, expected, got, what)
        info = _sidecar(run, out, format, signature, diffs, seconds)
        staged[sidecar].write_text(json.dumps(info, indent=2) + "\n")
    return info


def _save_pt2(program: torch.export.ExportedProgram, path: Path) -> None:
    # the fast variant's channels-last weights make torch.export.save warn ("No complete tensor found in the
    # group"): they fill their storage but are not contiguous, which its check looks for; they are saved
    # with their strides, and the check below runs the program loaded from this very file
    try:
        with _quiet():
            torch.export.save(program, path)
    except Exception as exc:
        raise ExportError(
            f"torch.export.save cannot save the program: {type(exc).__name__}: {first_line(exc)[:240]}"
        ) from None


def _run_pt2(path: Path, inputs: tuple[Tensor, ...], device: torch.device) -> tuple[Tensor, ...]:
    try:
        with _quiet():
            loaded = torch.export.load(path)
        with _full_float32(device), torch.no_grad():
            return tuple(loaded.module()(*inputs))
    except Exception as exc:
        raise ExportError(
            f"the saved program cannot be loaded and run again: {type(exc).__name__}: {first_line(exc)[:240]}"
        ) from None


def _to_onnx(
    program: torch.export.ExportedProgram, module: ExportModule, signature: Signature, inputs: tuple[Tensor, ...]
) -> Any:
    try:
        with _quiet(), contextlib.redirect_stdout(io.StringIO()):
            return torch.onnx.export(
                program,
                inputs,
                dynamo=True,
                input_names=[n for n, _ in signature.inputs],
                output_names=list(module.output_names),
                external_data=False,
                verbose=False,
            )
    except Exception as exc:
        raise ExportError(
            f"torch.onnx.export cannot convert this model: {type(exc).__name__}: {first_line(exc)[:240]}"
        ) from None


def _save_onnx(onnx_program: Any, path: Path) -> None:
    try:
        with _quiet():
            onnx_program.save(path, external_data=False)
    except Exception as exc:  # e.g. a model over protobuf's 2 GB
        raise ExportError(f"cannot save the ONNX model: {type(exc).__name__}: {first_line(exc)[:240]}") from None


def _run_onnx(path: Path, signature: Signature, inputs: tuple[Tensor, ...]) -> tuple[Any, ...]:
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3
    feed = {name: x.detach().cpu().numpy() for (name, _), x in zip(signature.inputs, inputs)}
    try:
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return tuple(torch.from_numpy(y) for y in session.run(None, feed))
    except Exception as exc:
        raise ExportError(
            f"onnxruntime cannot run the saved ONNX model: {type(exc).__name__}: {first_line(exc)[:240]}"
        ) from None


def _sidecar(
    run: LoadedRun,
    out: Path,
    format: str,
    signature: Signature,
    diffs: dict[str, float],
    seconds: float,
) -> dict[str, Any]:
    model = run.config.model
    names = [n for n, _ in signature.inputs]
    outputs = [n for n, _ in signature.outputs]
    if format == "torch-export":
        call = f"torch.export.load({out.name!r}).module()({', '.join(names)}) -> ({', '.join(outputs)})"
    else:
        call = (
            f"onnxruntime.InferenceSession({out.name!r}).run(None, {{{', '.join(repr(n) + ': ...' for n in names)}}})"
        )
    info: dict[str, Any] = {
        "format": "pmapnet-export",
        "program": format,
        "file": out.name,
        "call": call,
        **signature.to_dict(),
        "batch_size": signature.inputs[0][1][0],
        "device": str(run.device),
        "run": str(Path(run.run_dir).resolve()),
        "kind": run.kind.name,
        "step": run.step,
        "grid": run.grid.to_dict(),
        "model": {"fusion": model.fusion, "variant": model.variant, "bev_source": model.bev_source},
        "bev_source": signature.bev_source,
        "check": {
            "inputs": "seeded synthetic batch: bev N(0, 1), sd and observation U[0, 1)",
            "max_abs_diff": diffs,
            "max_abs_diff_all": max(diffs.values()),
            "tolerance": f"{TOLERANCE:g} x max(1, the output's largest |value|)",
        },
        "export_seconds": round(seconds, 3),
        "pmapnet_version": __version__,
        "torch_version": torch.__version__,
    }
    if run.kind.name == "refine":
        info["model"]["refine_input"] = run.config.refine.input
        info["model"]["mae_variant"] = run.config.mae.variant
    if format == "onnx":
        import onnx

        info["onnx_version"] = onnx.__version__
    return info
