"""``sdprior rasterize``: SD-prior rasters of ego poses (an .npy array and/or a PNG a person can read)."""

from __future__ import annotations

import argparse

from .. import pose_args, raster_args


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "rasterize",
        help="rasterise the SD prior around ego poses",
        description=(
            "Rasterise SD-map centre lines into ego patches (N, C, H, W): H = width/res rows (row grows to "
            "the ego's left), W = length/res columns (column grows forward), as HDMapNet/P-MapNet lay them out."
        ),
    )
    raster_args.add_sdmap_arguments(parser)
    pose_args.add_pose_arguments(parser)
    raster_args.add_patch_arguments(parser)
    raster_args.add_sd_raster_arguments(parser)
    out = parser.add_argument_group("output")
    out.add_argument("--out", metavar="FILE.npy", help="write the (N, C, H, W) array here")
    out.add_argument("--png", metavar="FILE.png", help="write a picture of the rasters (first 8 samples)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import save_npy_atomic
    from sdprior.raster.png import save_raster_png
    from sdprior.raster.sd import rasterize
    from sdprior.store import load_sdmap

    raster_args.check_outputs(npy=[args.out], png=[args.png])
    poses = raster_args.canonical_cities(pose_args.poses_from_args(args), args.cities)
    stores = raster_args.stores_from_args(args, poses.unique_cities())
    rows_by_store = raster_args.rows_by_store(stores, poses.cities)
    parts = {}
    for store, rows in rows_by_store.items():  # one store per city: samples may span several cities
        parts[store] = rasterize(
            load_sdmap(store),
            poses.poses[rows],
            range_m=args.range_m,
            resolution=args.resolution,
            thickness_px=args.thickness_px,
            thickness_m=args.thickness_m,
            channels=args.channels,
            noise_xy_m=args.noise_xy_m,
            noise_yaw_deg=args.noise_yaw_deg,
            seed=args.seed,
            sample_indices=rows,
        )
    first = next(iter(parts.values()))
    rasters = np.zeros((len(poses), *first.shape[1:]), dtype=first.dtype)
    for store, rows in rows_by_store.items():
        rasters[rows] = parts[store]
    city = ", ".join(sorted(str(c) for c in stores))
    if args.out:
        save_npy_atomic(args.out, rasters)
    if args.png:
        names = poses.sample_ids[:8]
        save_raster_png(
            args.png,
            rasters,
            poses.poses,
            args.range_m,
            args.resolution,
            title=f"SD prior, {city}: " + ", ".join(n[:12] for n in names),
        )
    lit = float(np.mean(rasters > 0)) if rasters.dtype == np.uint8 else float(np.mean(rasters == 0))
    print(
        f"{len(poses)} sample(s), {city}: array {tuple(rasters.shape)} {rasters.dtype} "
        f"({args.channels}), {100 * lit:.2f}% of pixels on a road"
        + (f" -> {args.out}" if args.out else "")
        + (f", {args.png}" if args.png else "")
    )
    return 0
