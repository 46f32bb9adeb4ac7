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

from .. import raster_args, sensor_args

HELP = "project one sample's camera images onto the ground plane (nuScenes or Argoverse 2): .npy and a PNG"
DESCRIPTION = __doc__.split("\n\n", 1)[1] if __doc__ else None
FORMATTER_CLASS = argparse.RawDescriptionHelpFormatter
PARAMETER_FLAGS = {"cameras": "--cameras", "timestamp_ns": "--timestamp"}

#: HDMapNet's / P-MapNet's 60 x 30 m at 0.15 m
DEFAULT_RANGE_M, DEFAULT_RESOLUTION_M = (60.0, 30.0), 0.15


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sample = sensor_args.add_sample_arguments(parser, "Argoverse 2 sample timestamp (a LiDAR sweep's), ns")
    sample.add_argument(
        "--cameras",
        metavar="NAME,...",
        help="cameras to project (default all: nuScenes' six CAM_*, AV2's seven ring_*)",
    )
    out = parser.add_argument_group("output", "written together, or not at all when the command fails")
    out.add_argument("--out", metavar="BEV.npy", help="write the (3, H, W) uint8 RGB projection here")
    out.add_argument("--png", metavar="FILE.png", help="write a picture of it with the HD and SD maps over it")
    out.add_argument("--title", metavar="TEXT", help="the PNG's title (default: the sample and its cameras)")
    sensor_args.add_map_arguments(parser)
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
    from sdprior.sensors.cameras import check_images_exist
    from sdprior.sensors.ground_projection import ground_pixel_maps, ipm
    from sdprior.sensors.images import read_images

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

    choice = sensor_args.chosen_sample(args)
    if choice.token is not None:
        from sdprior.sensors.cameras import NUSCENES_CAMERAS

        names = parse_names(args.cameras, NUSCENES_CAMERAS, NUSCENES_CAMERAS)
        tables = nuscenes_tables(args.dataroot, args.nuscenes_version, names)
        frames = nuscenes_camera_frames(tables, choice.token, names)
        return frames, sensor_args.nuscenes_sample(args, tables.dataroot, tables.version, choice.token)
    assert choice.stamp is not None
    frames = AV2CameraRig(args.av2_log).frames(choice.stamp, args.cameras)
    return frames, sensor_args.av2_sample(args, choice.stamp, id_chars=12)


def _picture(
    args: argparse.Namespace, path: Path, bev: Any, seen: Any, frames: list[Any], sample: dict[str, Any], spec: Any
) -> str:
    """Draw the PNG; returns the note for the summary line (the maps drawn)."""
    import numpy as np

    from sdprior.raster.ipm_png import save_ipm_png

    grid, pose = spec.grid, np.asarray(sample["pose"], dtype=np.float64)
    maps = sensor_args.picture_maps(args, sample, pose, spec)
    save_ipm_png(
        path,
        bev,
        grid,
        seen=seen,
        hd=maps.hd_raster,
        sd=maps.sd_raster,
        title=args.title or f"IPM {sample['short']}: {len(frames)} camera(s) on the ground plane z = 0",
        label=sensor_args.pose_label(sample["city"], pose, grid),
    )
    return f" [{'; '.join(maps.notes)}]"
