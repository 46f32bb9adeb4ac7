"""What the one-sample sensor commands (``sdprior lidar``, ``sdprior ipm``) share: the sample options
(``--dataroot --token`` or ``--av2-log --timestamp``) and their checks, the sample's pose, city and HD
source, the map options of the picture and its SD prior, and the picture's pose label."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdprior.errors import ConfigError, SdpriorError, first_line


def add_sample_arguments(parser: argparse.ArgumentParser, timestamp_help: str) -> argparse._ArgumentGroup:
    """The "sample (one of)" group (returned, for a command's own sample options)."""
    sample = parser.add_argument_group("sample (one of)")
    sample.add_argument("--dataroot", metavar="DIR", help="nuScenes dataroot (with --token)")
    sample.add_argument(
        "--version", dest="nuscenes_version", metavar="V", help="nuScenes version (default: the only one)"
    )
    sample.add_argument("--token", metavar="SAMPLE_TOKEN", help="nuScenes sample token")
    sample.add_argument("--av2-log", metavar="LOG_DIR", help="Argoverse 2 log directory (with --timestamp)")
    sample.add_argument("--timestamp", metavar="NS", help=timestamp_help)
    return sample


def add_map_arguments(parser: argparse.ArgumentParser) -> None:
    """The "maps drawn over the PNG" group: ``--hdmap``, ``--sdmap``, ``--city``, ``--no-sd``."""
    maps = parser.add_argument_group("maps drawn over the PNG")
    maps.add_argument(
        "--hdmap",
        default="auto",
        metavar="SRC",
        help="HD ground truth: a nuScenes map-expansion JSON or AV2 log dir, 'auto' (default: the dataset's "
        "own where it has one) or 'none'",
    )
    maps.add_argument("--sdmap", metavar="STORE", help="SD-map store (default: the sample city's store, if any)")
    maps.add_argument("--city", metavar="NAME", help="use this city's default SD-map store")
    maps.add_argument("--no-sd", action="store_true", help="draw no SD prior")


@dataclass(frozen=True)
class SampleChoice:
    """The sample the options name: a nuScenes ``token`` (stripped) or an Argoverse 2 ``stamp`` (ns)."""

    token: str | None = None
    stamp: int | None = None


def chosen_sample(args: argparse.Namespace) -> SampleChoice:
    """The options' sample, checked: one of the two forms, each with only its own options."""
    nusc, av2 = args.dataroot is not None, args.av2_log is not None
    if nusc == av2:
        raise ConfigError("give one sample: --dataroot DIR --token T, or --av2-log DIR --timestamp NS")
    if nusc:
        if args.timestamp:
            raise ConfigError("--timestamp goes with --av2-log, not --dataroot")
        if not args.token:
            raise ConfigError("--dataroot needs --token SAMPLE_TOKEN")
        return SampleChoice(token=args.token.strip())
    if args.token or args.nuscenes_version:
        raise ConfigError("--token and --version go with --dataroot, not --av2-log")
    if not args.timestamp:
        raise ConfigError("--av2-log needs --timestamp NS")
    try:
        return SampleChoice(stamp=int(str(args.timestamp).strip()))
    except ValueError:
        raise ConfigError(f"--timestamp {args.timestamp!r}: expected an integer number of nanoseconds") from None


def nuscenes_sample(args: argparse.Namespace, dataroot: Path, version: str, token: str) -> dict[str, Any]:
    """What the picture needs of a nuScenes sample: ``name``, ``short``, ``pose`` (city x, y m, yaw deg),
    ``city`` and ``hd`` (the map-expansion JSON of its location for ``--hdmap auto`` where it exists)."""
    from sdprior.poses.nuscenes import NuScenesPoses

    pose, city = NuScenesPoses(dataroot, version).pose(token)
    hd = None
    if args.hdmap == "auto":
        from sdprior.hdmap.nuscenes import map_expansion_dir

        candidate = map_expansion_dir(dataroot) / f"{city}.json"
        hd = str(candidate) if candidate.is_file() else None
    return _with_hd(args, f"nuScenes sample {token}", f"nuScenes {token[:12]}", pose, city, hd)


def av2_sample(args: argparse.Namespace, stamp: int, id_chars: int) -> dict[str, Any]:
    """What the picture needs of the Argoverse 2 sample at ``stamp`` (ns) of ``--av2-log`` (as
    :func:`nuscenes_sample`; the log's own map for ``--hdmap auto``; ``short`` keeps ``id_chars`` of the
    log id)."""
    from sdprior.poses.av2 import AV2Log

    log = AV2Log(args.av2_log)
    hd = str(log.log_dir) if args.hdmap == "auto" else None
    name, short = f"Argoverse 2 log {log.log_id} @ {stamp}", f"AV2 {log.log_id[:id_chars]} @ {stamp}"
    return _with_hd(args, name, short, log.pose_at(stamp), log.city, hd)


def _with_hd(args: argparse.Namespace, name: str, short: str, pose: Any, city: Any, hd: str | None) -> dict[str, Any]:
    if args.hdmap not in ("auto", "none"):
        hd = args.hdmap
    return {"name": name, "short": short, "pose": pose, "city": city, "hd": hd}


@dataclass
class PictureMaps:
    """The maps drawn over a sensor picture: the loaded HD map and its raster (or ``None``), the SD raster
    (or ``None``) and the notes for the summary line."""

    hdmap: Any
    hd_raster: Any
    sd_raster: Any
    notes: list[str]


def picture_maps(args: argparse.Namespace, sample: dict[str, Any], pose: Any, spec: Any) -> PictureMaps:
    """The HD ground truth of ``sample["hd"]`` (where there is one) and the SD prior (unless ``--no-sd``)
    rasterised at ``pose`` (city x, y m, yaw deg) on ``spec``."""
    hdmap = hd_raster = sd_raster = None
    if sample["hd"] is not None:
        from sdprior.hdmap import load_hdmap
        from sdprior.raster.hd import rasterize_hdmap

        hdmap = load_hdmap(sample["hd"])
        hd_raster = rasterize_hdmap(hdmap, pose[None], spec=spec).semantic[0]
        notes = [f"HD map {Path(sample['hd']).name}"]
    else:
        notes = ["no HD map"]
    if not args.no_sd:
        sd_raster, sd_note = sd_prior(args, sample, pose, spec)
        notes.append(sd_note)
    return PictureMaps(hdmap, hd_raster, sd_raster, notes)


def sd_prior(args: argparse.Namespace, sample: dict[str, Any], pose: Any, spec: Any) -> tuple[Any, str]:
    """(SD raster or None, note): the given store must work; the city's default store is used if it exists."""
    from sdprior import routing
    from sdprior.raster.sd import rasterize

    given = args.sdmap is not None or args.city is not None
    try:
        stores = routing.resolve_stores(
            [sample["city"]], [args.sdmap] if args.sdmap else None, [args.city] if args.city else None
        )
    except SdpriorError as exc:
        if given:
            raise
        print(f"sdprior: note: no SD prior drawn ({first_line(exc)})", file=sys.stderr)
        return None, "no SD map"
    store = next(iter(stores.values()))
    return rasterize(str(store), pose[None], spec=spec)[0], f"SD {Path(store).name}"


def pose_label(city: Any, pose: Any, grid: Any) -> str:
    """The picture's bottom line: city, pose (x, y m, yaw deg) and patch."""
    x, y, yaw = pose
    return (
        f"{city}  pose x={x:.1f} m  y={y:.1f} m  yaw={yaw:.1f} deg   "
        f"{grid.range_x:g} x {grid.range_y:g} m @ {grid.resolution:g} m/px"
    )
