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
    out = parser.add_argument_group("output", "written together, or not at all when the command fails")
    out.add_argument("--out", metavar="FILE.npy", help="write the (N, C, H, W) array here")
    out.add_argument("--png", metavar="FILE.png", help="write a picture of the rasters (first 8 samples)")
    out.add_argument(
        "--vectors",
        metavar="FILE.parquet",
        help="write the SD polylines clipped to each patch with their OSM attributes (GeoParquet, one row per "
        "piece, ego and city frame; the same poses and noise as the rasters)",
    )
    raster_args.add_run_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from sdprior.atomicio import AtomicOutputs, close_npy, npy_bytes, open_npy
    from sdprior.raster import save_raster_png
    from sdprior.raster.stream import PREVIEW_SAMPLES, sd_sample_bytes, stream_sd_rasters, working_bytes
    from sdprior.routing import rows_by_store

    raster_args.check_outputs(
        args,
        {
            "--out": (args.out, raster_args.NPY),
            "--png": (args.png, raster_args.PNG),
            "--vectors": (args.vectors, (".parquet",)),
        },
    )
    spec, noise = raster_args.spec_from_args(args), raster_args.noise_from_args(args)
    poses = raster_args.canonical_cities(pose_args.required_poses(args), args.cities)
    stores = raster_args.stores_from_args(args, poses.unique_cities())
    groups = rows_by_store(stores, poses.cities)
    shape = (len(poses), spec.n_channels, *spec.grid.shape)
    sample = sd_sample_bytes(spec)
    raster_args.check_job_size(
        args,
        f"rasterising {spec.n_channels} x {spec.grid.height} x {spec.grid.width} px samples",
        working_bytes(len(poses), sample, bool(args.png)),
        {args.out: npy_bytes(shape, spec.dtype)},
    )
    city = ", ".join(sorted(str(c) for c in stores))
    vectors = _vectors(args, groups, poses, spec, noise) if args.vectors else None  # before anything is written
    with AtomicOutputs([args.out, args.png, args.vectors]) as staged:
        array = open_npy(staged[args.out], shape, spec.dtype) if args.out else None
        result = stream_sd_rasters(
            groups, poses.poses, spec, noise, out=array, progress=raster_args.progress_from_args(args)
        )
        if array is not None:
            close_npy(staged[args.out], array)
            del array  # the memory map closes before the rename
        if args.png:
            names = poses.sample_ids[:PREVIEW_SAMPLES]
            save_raster_png(
                staged[args.png],
                result.preview,
                poses.poses[:PREVIEW_SAMPLES],
                grid=spec.grid,
                title=f"SD prior, {city}: " + ", ".join(n[:12] for n in names),
            )
        if vectors is not None:
            from sdprior.vectors import write_vectors

            write_vectors(staged[args.vectors], vectors)
    print(
        f"{len(poses)} sample(s), {city}: array {shape} {spec.dtype} "
        f"({spec.channels}), {100 * result.lit:.2f}% of pixels on a road"
        + (f" -> {args.out}" if args.out else "")
        + (f", {args.png}" if args.png else "")
        + (f", {len(vectors)} SD pieces -> {args.vectors}" if vectors is not None else "")
    )
    return 0


def _vectors(args: argparse.Namespace, groups, poses, spec, noise):  # -> GeoDataFrame
    """The SD-vector frame of --vectors; poses without ids of their own are named by their row ("0", "1"...)."""
    from sdprior.vectors.sd_frame import sd_vectors_frame

    ids = poses.sample_ids if _has_ids(args) else [str(i) for i in range(len(poses))]
    return sd_vectors_frame(groups, poses.poses, ids, spec.grid, noise, poses.cities)


def _has_ids(args: argparse.Namespace) -> bool:
    """Whether the pose source names its samples (a dataset, a CSV pose file with a sample_id column)."""
    if args.pose:
        return False
    if args.poses:
        if not str(args.poses).lower().endswith(".csv"):
            return False
        import csv

        with open(args.poses, newline="") as fh:
            header = next(csv.reader(fh), [])
        return "sample_id" in [h.strip() for h in header]
    return True
