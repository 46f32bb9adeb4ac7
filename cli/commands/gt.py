"""``sdprior gt``: HD-map ground-truth rasters (divider, ped_crossing, boundary) of ego poses."""

from __future__ import annotations

import argparse
from pathlib import Path

from sdprior.errors import SdpriorError

from .. import pose_args, raster_args


class GTOptionError(SdpriorError):
    """Malformed ``sdprior gt`` options."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "gt",
        help="rasterise HD-map ground truth around ego poses",
        description=(
            "Rasterise an HD map (nuScenes map expansion JSON or Argoverse 2 log directory) into ego patches "
            "(N, 3, H, W), channels divider, ped_crossing, boundary, in the layout of 'sdprior rasterize'."
        ),
    )
    parser.add_argument("--hdmap", metavar="SRC",
                        help="nuScenes map-expansion JSON or AV2 log directory (default: the pose source's own map: "
                             "<dataroot>/maps/expansion/<location>.json, or the --av2-log directory)")
    pose_args.add_pose_arguments(parser)
    raster_args.add_patch_arguments(parser)
    raster_args.add_sdmap_arguments(parser)
    out = parser.add_argument_group("output")
    out.add_argument("--out", metavar="FILE.npy", help="write the (N, 3, H, W) uint8 array here")
    out.add_argument("--instances", metavar="FILE.npy", help="also write (N, 3, H, W) int32 instance ids")
    out.add_argument("--directions", metavar="FILE.npy", help="also write (N, 37, H, W) uint8 HDMapNet direction masks")
    out.add_argument("--png", metavar="FILE.png",
                     help="picture of the ground truth; with --sdmap/--city, drawn over the SD prior")
    parser.set_defaults(func=run)


def _hd_source(args: argparse.Namespace, cities: list[str]) -> Path:
    if args.hdmap:
        return Path(args.hdmap)
    if args.av2_log:
        return Path(args.av2_log)
    if args.dataroot and len(cities) == 1:
        return Path(args.dataroot) / "maps" / "expansion" / f"{cities[0]}.json"
    if args.dataroot and len(cities) > 1:
        raise GTOptionError(f"the samples span several maps ({', '.join(cities)}); give the tokens of one "
                            "location at a time, or --hdmap SRC")
    raise GTOptionError("give --hdmap SRC (a nuScenes map-expansion JSON or an Argoverse 2 log directory)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import check_writable, save_npy_atomic
    from sdprior.hdmap import load_hdmap
    from sdprior.raster.hd import rasterize_hdmap
    from sdprior.raster.png import save_raster_png

    for target in (args.out, args.instances, args.directions, args.png):
        if target:
            check_writable(target)
    poses = pose_args.poses_from_args(args)
    hdmap = load_hdmap(_hd_source(args, poses.unique_cities()))
    known = {c for c in poses.unique_cities()}
    if hdmap.city and known and known != {hdmap.city}:
        raise GTOptionError(f"the samples are in {', '.join(sorted(known))} but the HD map is of {hdmap.city!r}")
    extras = bool(args.instances or args.directions)
    result = rasterize_hdmap(hdmap, poses.poses, range_m=args.range_m, resolution=args.resolution,
                             thickness_px=args.thickness_px, instances=bool(args.instances), directions=bool(args.directions))
    gt = result.semantic if extras else result
    if args.out:
        save_npy_atomic(args.out, gt)
    if args.instances:
        save_npy_atomic(args.instances, result.instances)
    if args.directions:
        save_npy_atomic(args.directions, result.directions)
    if args.png:
        sd = None
        if args.sdmap or args.city:
            from sdprior.raster.sd import rasterize
            from sdprior.store import load_sdmap

            store = next(iter(raster_args.stores_from_args(args, poses.unique_cities()).values()))
            sd = rasterize(load_sdmap(store), poses.poses, range_m=args.range_m, resolution=args.resolution,
                           thickness_px=args.thickness_px)
        title = f"HD ground truth{' over SD prior' if sd is not None else ''}, {hdmap.city or ''}"
        if sd is not None:
            save_raster_png(args.png, sd, poses.poses, args.range_m, args.resolution, overlay=gt,
                            overlay_names=["divider", "ped_crossing", "boundary"], title=title)
        else:
            save_raster_png(args.png, gt, poses.poses, args.range_m, args.resolution, title=title)
    per_class = ", ".join(f"{name} {100 * float(np.mean(gt[:, c])):.2f}%" for c, name in enumerate(("divider", "ped_crossing", "boundary")))
    print(f"{len(poses)} sample(s): ground truth {tuple(gt.shape)} uint8 ({per_class} of pixels)"
          + (f" -> {args.out}" if args.out else "") + (f", {args.png}" if args.png else ""))
    return 0
