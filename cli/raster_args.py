"""Raster and SD-map options shared by ``sdprior rasterize``, ``sdprior gt`` and ``sdprior cache``."""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from sdprior import routing
from sdprior.errors import ConfigError, first_line
from sdprior.settings import (
    CHANNEL_MODES,
    DEFAULT_CHANNELS,
    DEFAULT_RANGE_M,
    DEFAULT_RESOLUTION_M,
    DEFAULT_THICKNESS_PX,
)

if TYPE_CHECKING:
    from sdprior.grid import PoseNoise, RasterSpec
    from sdprior.poses.poseset import PoseSet


def parse_range(text: str) -> tuple[float, float]:
    """``"120x60"`` -> (120.0, 60.0): patch length forward x width sideways, metres."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        length, width = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LENGTHxWIDTH in metres, e.g. 120x60 (got {text!r})") from None
    if not (0 < length < float("inf") and 0 < width < float("inf")):
        raise argparse.ArgumentTypeError(f"range must be positive and finite (got {text!r})")
    return length, width


def add_range_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup, help: str) -> None:
    """--range XxY (``range_m``, default :data:`~sdprior.settings.DEFAULT_RANGE_M`); ``{default}`` in
    ``help`` stands for the default, written as on the command line."""
    parser.add_argument(
        "--range",
        dest="range_m",
        type=parse_range,
        default=DEFAULT_RANGE_M,
        metavar="XxY",
        help=help.format(default=f"{DEFAULT_RANGE_M[0]:g}x{DEFAULT_RANGE_M[1]:g}"),
    )


def add_patch_arguments(parser: argparse.ArgumentParser) -> None:
    """--range, --res, --thickness / --thickness-m."""
    group = parser.add_argument_group("patch")
    add_range_argument(
        group, "patch length forward x width sideways, metres (default {default}; paper: 60x30, 120x60, 240x60)"
    )
    group.add_argument(
        "--res",
        dest="resolution",
        type=float,
        default=DEFAULT_RESOLUTION_M,
        metavar="M",
        help=f"metres per pixel (default {DEFAULT_RESOLUTION_M})",
    )
    thickness = group.add_mutually_exclusive_group()
    thickness.add_argument(
        "--thickness",
        dest="thickness_px",
        type=int,
        default=DEFAULT_THICKNESS_PX,
        metavar="PX",
        help=f"line thickness in pixels (default {DEFAULT_THICKNESS_PX}, P-MapNet's)",
    )
    thickness.add_argument("--thickness-m", type=float, metavar="M", help="line thickness in metres")


def add_sd_raster_arguments(parser: argparse.ArgumentParser) -> None:
    """--channels and the misalignment augmentation options."""
    group = parser.add_argument_group("SD prior")
    group.add_argument(
        "--channels",
        choices=CHANNEL_MODES,
        default=DEFAULT_CHANNELS,
        help="skeleton (1 plane), category (road/link/special/service), direction (angle classes), "
        "distance (float32 metres to the nearest line)",
    )
    group.add_argument(
        "--noise-xy",
        dest="noise_xy_m",
        type=float,
        default=0.0,
        metavar="M",
        help="std of simulated GPS/OSM position misalignment, metres (default 0)",
    )
    group.add_argument(
        "--noise-yaw",
        dest="noise_yaw_deg",
        type=float,
        default=0.0,
        metavar="DEG",
        help="std of simulated heading misalignment, degrees (default 0)",
    )
    group.add_argument("--seed", type=int, default=0, help="seed of the misalignment noise (default 0)")


def add_sdmap_arguments(parser: argparse.ArgumentParser, multiple: bool = False) -> None:
    """--sdmap STORE (repeatable when ``multiple``) or --city NAME (its default store), --cities FILE."""
    group = parser.add_argument_group("SD map")
    source = group.add_mutually_exclusive_group()
    source.add_argument(
        "--sdmap",
        action="append" if multiple else "store",
        metavar="STORE",
        help="SD-map store from 'sdprior extract'" + (" (repeatable: one per city)" if multiple else ""),
    )
    source.add_argument(
        "--city",
        action="append" if multiple else "store",
        metavar="NAME",
        help="use the city's default store (boston-seaport: built from the embedded data on first use)",
    )
    group.add_argument("--cities", metavar="FILE", help="TOML or JSON file of user-defined cities")


#: name endings of the outputs: .npy arrays, .png pictures
NPY = (".npy",)
PNG = (".png",)

# the input files a command may read, as (flag, attribute): an output must be none of them
_INPUTS = (("--sdmap", "sdmap"), ("--poses", "poses"), ("--hdmap", "hdmap"), ("--cities", "cities"))


def check_outputs(args: argparse.Namespace, outputs: Mapping[str, tuple[str | None, Sequence[str]]]) -> None:
    """Before any work (:func:`sdprior.atomicio.check_outputs`): each output (flag -> (path or ``None``,
    its name endings)) has the extension of what will be in it, is no other output nor an input file of
    the command (--sdmap, --poses, --hdmap, --cities), and can be written; stale temporaries of killed
    runs are removed."""
    from sdprior.atomicio import check_outputs as check

    inputs: dict[str, str | None] = {}
    for flag, name in _INPUTS:
        value = getattr(args, name, None)
        for k, path in enumerate(value if isinstance(value, list) else [value]):
            inputs[flag if k == 0 else f"{flag} #{k + 1}"] = path
    check(outputs, inputs)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """--quiet (no progress bar) and --force (skip the memory and disk checks)."""
    group = parser.add_argument_group("run")
    group.add_argument(
        "--quiet", action="store_true", help="no progress bar (there is none either when stderr is not a terminal)"
    )
    group.add_argument(
        "--force",
        action="store_true",
        help="run even when the estimated memory or disk space the job needs exceeds what is free "
        "(checked before it starts, with the estimate in the message)",
    )


def progress_from_args(args: argparse.Namespace) -> bool | None:
    """tqdm bar on stderr: never with --quiet, else when stderr is a terminal (``None``)."""
    return False if getattr(args, "quiet", False) else None


def check_job_size(
    args: argparse.Namespace, what: str, memory_bytes: float, npy_outputs: Mapping[str | None, float]
) -> None:
    """Refuse a job whose working memory (``memory_bytes``) or ``.npy`` outputs (path -> bytes; ``None``
    paths ignored) exceed the available memory or free disk, unless --force."""
    from sdprior.atomicio import check_disk, check_memory

    if getattr(args, "force", False):
        return
    check_memory(memory_bytes, what, "use a smaller --range or a coarser --res, or --force to run it anyway")
    check_disk(
        {path: size for path, size in npy_outputs.items() if path},
        "write them elsewhere, use fewer poses, a smaller --range or a coarser --res, or --force to run it anyway",
    )


def spec_from_args(args: argparse.Namespace) -> RasterSpec:
    """The :class:`~sdprior.grid.RasterSpec` of --range, --res, --thickness / --thickness-m and --channels
    (skeleton where the command has no --channels)."""
    from sdprior.grid import RasterSpec

    return RasterSpec.make(
        args.range_m,
        args.resolution,
        args.thickness_px,
        args.thickness_m,
        getattr(args, "channels", DEFAULT_CHANNELS),
    )


def noise_from_args(args: argparse.Namespace) -> PoseNoise:
    """The :class:`~sdprior.grid.PoseNoise` of --noise-xy, --noise-yaw and --seed."""
    from sdprior.grid import PoseNoise

    return PoseNoise(args.noise_xy_m, args.noise_yaw_deg, args.seed)


def canonical_cities(poses: PoseSet, cities_file: str | None = None) -> PoseSet:
    """:func:`sdprior.routing.canonical_cities`: a copy of ``poses`` with registry city names."""
    return routing.canonical_cities(poses, cities_file)


# the parameters of sdprior.routing.resolve_stores, as this command's flags (in its messages only)
_STORE_FLAGS = {"sdmaps=": "--sdmap ", "cities=": "--city "}


def stores_from_args(args: argparse.Namespace, sample_cities: Sequence[str | None]) -> dict[str | None, Path]:
    """City -> store path for --sdmap / --city (and --cities FILE), by
    :func:`sdprior.routing.resolve_stores`; its messages name the flags."""
    try:
        return routing.resolve_stores(
            sample_cities, _as_list(args.sdmap), _as_list(args.city), getattr(args, "cities", None)
        )
    except ConfigError as exc:
        message = first_line(exc)
        for name, flag in _STORE_FLAGS.items():
            message = message.replace(name, flag)
        raise ConfigError(message) from None


def _as_list(value: object) -> list[str]:
    if value is None:
        return []
    return [str(v) for v in value] if isinstance(value, list) else [str(value)]
