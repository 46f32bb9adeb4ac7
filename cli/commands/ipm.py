"""``sdprior ipm``: one sample's camera images projected onto the ground plane, as a (3, H, W) .npy and a PNG.

    sdprior ipm (--dataroot DIR [--version V] --token SAMPLE_TOKEN | --av2-log LOG_DIR --timestamp NS)
                [--cameras NAME,...] [--range XxY] [--res M] --out BEV.npy [--png FILE.png]
                [--hdmap SRC|auto|none] [--sdmap STORE | --city NAME | --no-sd] [--thickness PX] [--title TEXT]

BEV.npy: uint8 (3, H, W) RGB in the HDMapNet patch layout (H = Y/res rows, row i at y = (i + 0.5) res - Y/2,
left; W = X/res columns, forward), 0 where no camera sees the ground. Every cell centre on the plane
z = 0 of the sample's ego frame goes ego(sample) -> global -> ego(camera time) -> camera -> pixel, each
camera with its own ego pose; only points in front of a camera and inside its image count, and where
cameras overlap a cell is their mean (bilinear samples). nuScenes: the sample's CAM_* key frames (default
all six); Argoverse 2: per ring camera the image nearest the timestamp (default all seven). This is the
non-learned IPM to check a dataset's calibration with, and the geometry of the learned camera encoder.

The PNG draws the HD ground truth (--hdmap auto: nuScenes <dataroot>/maps/expansion/<location>.json where
it exists, an AV2 log's own map) and the SD prior (--sdmap / --city, default the sample city's store where
one exists) over the projection.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from sdprior.errors import ConfigError

from .. import raster_args

HELP = "project one sample's camera images onto the ground plane (nuScenes or Argoverse 2): .npy and a PNG"
DESCRIPTION = __doc__.split("\n\n", 1)[1] if __doc__ else None
FORMATTER_CLASS = argparse.RawDescriptionHelpFormatter
PARAMETER_FLAGS = {"cameras": "--cameras", "timestamp_ns": "--timestamp"}

#: HDMapNet's / P-MapNet's 60 x 30 m at 0.15 m
DEFAULT_RANGE_M, DEFAULT_RESOLUTION_M = (60.0, 30.0), 0.15


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sample = parser.add_argument_group("sample (one of)")
    sample.add_argument("--dataroot", metavar="DIR", help="nuScenes dataroot (with --token)")
    sample.add_argument(
        "--version", dest="nuscenes_version", metavar="V", help="nuScenes version (default: the only one)"
    )
    sample.add_argument("--token", metavar="SAMPLE_TOKEN", help="nuScenes sample token")
    sample.add_argument("--av2-log", metavar="LOG_DIR", help="Argoverse 2 log directory (with --timestamp)")
    sample.add_argument("--timestamp", metavar="NS", help="Argoverse 2 sample timestamp (a LiDAR sweep's), ns")
    sample.add_argument(
        "--cameras",
        metavar="NAME,...",
        help="cameras to project (default all: nuScenes' six CAM_*, AV2's seven ring_*)",
    )
    out = parser.add_argument_group("output", "written together, or not at all when the command fails")
    out.add_argument("--out", metavar="BEV.npy", help="write the (3, H, W) uint8 RGB projection here")
    out.add_argument("--png", metavar="FILE.png", help="write a picture of it with the HD and SD maps over it")
    out.add_argument("--title", metavar="TEXT", help="the PNG's title (default: the sample and its cameras)")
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
    patch = parser.add_argument_group("patch")
    raster_args.add_range_argument(
        patch,
        f"patch length forward x width sideways, metres (default {DEFAULT_RANGE_M[0]:g}x{DEFAULT_RANGE_M[1]:g})",
    )
    patch.set_defaults(range_m=DEFAULT_RANGE_M)
    patch.add_argument(
        "--res",
        dest="resolution",
        type=float,
        default=DEFAULT_RESOLUTION_M,
        metavar="M",
        help=f"metres per cell (default {DEFAULT_RESOLUTION_M:g})",
    )
    patch.add_argument("--thickness", dest="thickness_px", type=int, default=2, metavar="PX", help="map line px (2)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import AtomicOutputs
    from sdprior.grid import RasterSpec
    from sdprior.sensors.cameras import check_images_exist, ground_pixel_maps, ipm, read_images

    if not args.out:
        raise ConfigError("give --out BEV.npy")
    raster_args.check_outputs(args, {"--out": (args.out, raster_args.NPY), "--png": (args.png, raster_args.PNG)})
    spec = RasterSpec.make(args.range_m, args.resolution, args.thickness_px)
    frames, sample = _frames(args)
    check_images_exist(frames)
    images = read_images(frames)  # every image decoded and its size checked before anything is written
    start = time.perf_counter()
    maps = ground_pixel_maps(frames, spec.grid)
    bev = ipm(frames, images, spec.grid, maps)
    seconds = time.perf_counter() - start
    seen = np.any([s for _, s in maps], axis=0)
    with AtomicOutputs([args.out, args.png]) as staged:
        with open(staged[args.out], "wb") as fh:
            np.save(fh, bev, allow_pickle=False)
        note = _picture(args, staged[args.png], bev, seen, frames, sample, spec) if args.png else ""
    dts = [f.dt for f in frames]
    print(
        f"{sample['name']}: {len(frames)} camera(s) ({', '.join(f.name for f in frames)}; dt {min(dts):+.3f}.."
        f"{max(dts):+.3f} s) -> {args.out} {tuple(bev.shape)} uint8, {100 * seen.mean():.1f}% of the patch seen, "
        f"projected in {1000 * seconds:.0f} ms" + (f"; {args.png}" if args.png else "") + note
    )
    return 0


def _frames(args: argparse.Namespace) -> tuple[list[Any], dict[str, Any]]:
    """(camera frames, what the picture needs: name, short name, pose, city, HD source)."""
    from sdprior.sensors.cameras import AV2CameraRig, nuscenes_camera_frames, nuscenes_tables
    from sdprior.sensors.cameras import camera_names as parse_names

    nusc, av2 = args.dataroot is not None, args.av2_log is not None
    if nusc == av2:
        raise ConfigError("give one sample: --dataroot DIR --token T, or --av2-log DIR --timestamp NS")
    if nusc:
        from sdprior.sensors.cameras import NUSCENES_CAMERAS

        if args.timestamp:
            raise ConfigError("--timestamp goes with --av2-log, not --dataroot")
        if not args.token:
            raise ConfigError("--dataroot needs --token SAMPLE_TOKEN")
        token = args.token.strip()
        names = parse_names(args.cameras, NUSCENES_CAMERAS, NUSCENES_CAMERAS)
        tables = nuscenes_tables(args.dataroot, args.nuscenes_version, names)
        frames = nuscenes_camera_frames(tables, token, names)
        from sdprior.poses.nuscenes import NuScenesPoses

        pose, city = NuScenesPoses(tables.dataroot, tables.version).pose(token)
        hd = None
        if args.hdmap == "auto":
            from sdprior.hdmap.nuscenes import map_expansion_dir

            candidate = map_expansion_dir(tables.dataroot) / f"{city}.json"
            hd = str(candidate) if candidate.is_file() else None
        name, short = f"nuScenes sample {token}", f"nuScenes {token[:12]}"
    else:
        if args.token or args.nuscenes_version:
            raise ConfigError("--token and --version go with --dataroot, not --av2-log")
        if not args.timestamp:
            raise ConfigError("--av2-log needs --timestamp NS")
        try:
            stamp = int(str(args.timestamp).strip())
        except ValueError:
            raise ConfigError(f"--timestamp {args.timestamp!r}: expected an integer number of nanoseconds") from None
        from sdprior.poses.av2 import AV2Log

        rig = AV2CameraRig(args.av2_log)
        frames = rig.frames(stamp, args.cameras)
        log = AV2Log(args.av2_log)
        pose, city = log.pose_at(stamp), log.city
        hd = str(log.log_dir) if args.hdmap == "auto" else None
        name, short = f"Argoverse 2 log {log.log_id} @ {stamp}", f"AV2 {log.log_id[:12]} @ {stamp}"
    if args.hdmap not in ("auto", "none"):
        hd = args.hdmap
    return frames, {"name": name, "short": short, "pose": pose, "city": city, "hd": hd}


def _picture(
    args: argparse.Namespace, path: Path, bev: Any, seen: Any, frames: list[Any], sample: dict[str, Any], spec: Any
) -> str:
    """Draw the PNG; returns the note for the summary line (the maps drawn)."""
    import numpy as np

    from sdprior.raster.ipm_png import save_ipm_png

    from .lidar import _sd  # the one "given store must work, the city's default if it exists" rule

    grid, pose = spec.grid, np.asarray(sample["pose"], dtype=np.float64)
    hd_raster, notes = None, []
    if sample["hd"] is not None:
        from sdprior.hdmap import load_hdmap
        from sdprior.raster.hd import rasterize_hdmap

        hd_raster = rasterize_hdmap(load_hdmap(sample["hd"]), pose[None], spec=spec).semantic[0]
        notes.append(f"HD map {Path(sample['hd']).name}")
    else:
        notes.append("no HD map")
    sd_raster = None
    if not args.no_sd:
        sd_raster, sd_note = _sd(args, sample, pose, spec)
        notes.append(sd_note)
    x, y, yaw = pose
    save_ipm_png(
        path,
        bev,
        grid,
        seen=seen,
        hd=hd_raster,
        sd=sd_raster,
        title=args.title or f"IPM {sample['short']}: {len(frames)} camera(s) on the ground plane z = 0",
        label=f"{sample['city']}  pose x={x:.1f} m  y={y:.1f} m  yaw={yaw:.1f} deg   "
        f"{grid.range_x:g} x {grid.range_y:g} m @ {grid.resolution:g} m/px",
    )
    return f" [{'; '.join(notes)}]"
