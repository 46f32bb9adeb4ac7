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
    parser.add_argument(
        "--hdmap",
        metavar="SRC",
        help="nuScenes map-expansion JSON or AV2 log directory (default: the pose source's own map: "
        "<dataroot>/maps/expansion/<location>.json, or the --av2-log directory)",
    )
    pose_args.add_pose_arguments(parser)
    raster_args.add_patch_arguments(parser)
    raster_args.add_sdmap_arguments(parser)
    out = parser.add_argument_group("output")
    out.add_argument("--out", metavar="FILE.npy", help="write the (N, 3, H, W) uint8 array here")
    out.add_argument("--instances", metavar="FILE.npy", help="also write (N, 3, H, W) int32 instance ids")
    out.add_argument("--directions", metavar="FILE.npy", help="also write (N, 37, H, W) uint8 HDMapNet direction masks")
    out.add_argument(
        "--png", metavar="FILE.png", help="picture of the ground truth; with --sdmap/--city, drawn over the SD prior"
    )
    parser.set_defaults(func=run)


def _hd_source(args: argparse.Namespace, cities: list[str]) -> Path:
    if args.hdmap:
        return Path(args.hdmap)
    if args.av2_log:
        return Path(args.av2_log)
    if args.dataroot and len(cities) == 1:
        return Path(args.dataroot) / "maps" / "expansion" / f"{cities[0]}.json"
    if args.dataroot and len(cities) > 1:
        raise GTOptionError(
            f"the samples span several maps ({', '.join(cities)}); give the tokens of one "
            "location at a time, or --hdmap SRC"
        )
    raise GTOptionError("give --hdmap SRC (a nuScenes map-expansion JSON or an Argoverse 2 log directory)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import save_npy_atomic
    from sdprior.hdmap import load_hdmap
    from sdprior.raster.hd import rasterize_hdmap
    from sdprior.raster.png import save_raster_png

    raster_args.check_outputs(npy=[args.out, args.instances, args.directions], png=[args.png])
    poses = raster_args.canonical_cities(pose_args.poses_from_args(args), args.cities)
    hdmap = load_hdmap(_hd_source(args, poses.unique_cities()))
    known = set(poses.unique_cities())
    if hdmap.city and known and known != {hdmap.city}:
        raise GTOptionError(f"the samples are in {', '.join(sorted(known))} but the HD map is of {hdmap.city!r}")
    patch = {
        "range_m": args.range_m,
        "resolution": args.resolution,
        "thickness_px": args.thickness_px,
        "thickness_m": args.thickness_m,
    }
    extras = bool(args.instances or args.directions)
    result = rasterize_hdmap(
        hdmap, poses.poses, instances=bool(args.instances), directions=bool(args.directions), **patch
    )
    gt = result.semantic if extras else result
    sd = None
    if args.png and (args.sdmap or args.city):  # everything is computed before any output is written
        from sdprior.raster.sd import rasterize
        from sdprior.store import load_sdmap

        stores = raster_args.stores_from_args(args, poses.unique_cities() or ([hdmap.city] if hdmap.city else []))
        sd = rasterize(load_sdmap(next(iter(stores.values()))), poses.poses, **patch)
    for target, array in (
        (args.out, gt),
        (args.instances, getattr(result, "instances", None)),
        (args.directions, getattr(result, "directions", None)),
    ):
        if target:
            save_npy_atomic(target, array)
    if args.png:
        title = f"HD ground truth{' over SD prior' if sd is not None else ''}, {hdmap.city or ''}"
        if sd is not None:
            save_raster_png(
                args.png,
                sd,
                poses.poses,
                args.range_m,
                args.resolution,
                overlay=gt,
                overlay_names=["divider", "ped_crossing", "boundary"],
                title=title,
            )
        else:
            save_raster_png(args.png, gt, poses.poses, args.range_m, args.resolution, title=title)
    classes = ("divider", "ped_crossing", "boundary")
    per_class = ", ".join(f"{name} {100 * float(np.mean(gt[:, c])):.2f}%" for c, name in enumerate(classes))
    print(
        f"{len(poses)} sample(s): ground truth {tuple(gt.shape)} uint8 ({per_class} of pixels)"
        + (f" -> {args.out}" if args.out else "")
        + (f", {args.png}" if args.png else "")
    )
    return 0
