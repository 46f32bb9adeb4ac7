"""``sdprior rasterize``: SD-prior rasters of ego poses (an .npy array and/or a PNG a person can read)."""

from __future__ import annotations

import argparse

from .. import pose_args, raster_args

HELP = "rasterise the SD prior around ego poses"
DESCRIPTION = (
    "Rasterise SD-map centre lines into ego patches (N, C, H, W): H = width/res rows (row grows to "
    "the ego's left), W = length/res columns (column grows forward), as HDMapNet/P-MapNet lay them out."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    raster_args.add_sdmap_arguments(parser)
    pose_args.add_pose_arguments(parser)
    raster_args.add_patch_arguments(parser)
    raster_args.add_sd_raster_arguments(parser)
    out = parser.add_argument_group("output")
    out.add_argument("--out", metavar="FILE.npy", help="write the (N, C, H, W) array here")
    out.add_argument("--png", metavar="FILE.png", help="write a picture of the rasters (first 8 samples)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import save_npy_atomic
    from sdprior.raster import rasterize, save_raster_png
    from sdprior.routing import rows_by_store

    raster_args.check_outputs(npy=[args.out], png=[args.png])
    spec, noise = raster_args.spec_from_args(args), raster_args.noise_from_args(args)
    poses = raster_args.canonical_cities(pose_args.required_poses(args), args.cities)
    stores = raster_args.stores_from_args(args, poses.unique_cities())
    groups = rows_by_store(stores, poses.cities)
    rasters = np.zeros((len(poses), spec.n_channels, *spec.grid.shape), dtype=spec.dtype)
    for store, rows in groups.items():  # one store per city: samples may span several cities
        rasters[rows] = rasterize(store, poses.poses[rows], sample_indices=rows, spec=spec, noise=noise)
    city = ", ".join(sorted(str(c) for c in stores))
    if args.out:
        save_npy_atomic(args.out, rasters)
    if args.png:
        names = poses.sample_ids[:8]
        save_raster_png(
            args.png,
            rasters,
            poses.poses,
            grid=spec.grid,
            title=f"SD prior, {city}: " + ", ".join(n[:12] for n in names),
        )
    lit = float(np.mean(rasters > 0)) if rasters.dtype == np.uint8 else float(np.mean(rasters == 0))
    print(
        f"{len(poses)} sample(s), {city}: array {tuple(rasters.shape)} {rasters.dtype} "
        f"({spec.channels}), {100 * lit:.2f}% of pixels on a road"
        + (f" -> {args.out}" if args.out else "")
        + (f", {args.png}" if args.png else "")
    )
    return 0
