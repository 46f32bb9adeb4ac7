"""``sdprior gt``: HD-map ground-truth rasters (divider, ped_crossing, boundary) of ego poses."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from sdprior.classes import CLASSES
from sdprior.errors import ConfigError
from sdprior.settings import N_DIRECTION_CLASSES

from .. import pose_args, raster_args

if TYPE_CHECKING:
    from sdprior.grid import EgoGrid
    from sdprior.hdmap import HDMap
    from sdprior.poses.poseset import PoseSet

HELP = "rasterise HD-map ground truth around ego poses"
DESCRIPTION = (
    "Rasterise an HD map (nuScenes map expansion JSON or Argoverse 2 log directory) into ego patches "
    f"(N, {len(CLASSES)}, H, W), channels {', '.join(CLASSES)}, in the layout of 'sdprior rasterize'."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--hdmap",
        metavar="SRC",
        help="nuScenes map-expansion JSON or AV2 log directory (default: the pose source's own map: "
        "<dataroot>/maps/expansion/<location>.json, or the --av2-log directory)",
    )
    pose_args.add_pose_arguments(parser)
    raster_args.add_patch_arguments(parser)
    raster_args.add_sdmap_arguments(parser)
    out = parser.add_argument_group("output", "written together, or not at all when the command fails")
    out.add_argument("--out", metavar="FILE.npy", help=f"write the (N, {len(CLASSES)}, H, W) uint8 array here")
    out.add_argument("--instances", metavar="FILE.npy", help=f"also write (N, {len(CLASSES)}, H, W) int32 instance ids")
    out.add_argument(
        "--directions",
        metavar="FILE.npy",
        help=f"also write (N, {N_DIRECTION_CLASSES + 1}, H, W) uint8 HDMapNet direction masks",
    )
    out.add_argument(
        "--png", metavar="FILE.png", help="picture of the ground truth; with --sdmap/--city, drawn over the SD prior"
    )
    out.add_argument(
        "--vectors",
        metavar="FILE.parquet",
        help="also (or only) write the ground truth as vectors: GeoParquet, one row per map line cut to the patch "
        "(sample_id, class, ego-frame geometry, city-frame geometry_city; see 'sdprior eval-vectors')",
    )
    raster_args.add_run_arguments(parser)


def _hd_source(args: argparse.Namespace, cities: list[str]) -> Path:
    """The HD map to read: --hdmap, the --av2-log directory, or the nuScenes location's map expansion."""
    if args.hdmap:
        return Path(args.hdmap)
    if args.av2_log:
        return Path(args.av2_log)
    if args.dataroot and len(cities) == 1:
        from sdprior.hdmap.nuscenes import map_expansion_path

        return map_expansion_path(args.dataroot, cities[0])
    if args.dataroot and len(cities) > 1:
        raise ConfigError(
            f"the samples span several maps ({', '.join(cities)}); give the tokens of one "
            "location at a time, or --hdmap SRC"
        )
    raise ConfigError("give --hdmap SRC (a nuScenes map-expansion JSON or an Argoverse 2 log directory)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import AtomicOutputs, close_npy, npy_bytes, open_npy
    from sdprior.hdmap import load_hdmap
    from sdprior.raster import rasterize, save_raster_png
    from sdprior.raster.stream import PREVIEW_SAMPLES, hd_sample_bytes, stream_hd_rasters, working_bytes

    npy = raster_args.NPY
    raster_args.check_outputs(
        args,
        {
            "--out": (args.out, npy),
            "--instances": (args.instances, npy),
            "--directions": (args.directions, npy),
            "--png": (args.png, raster_args.PNG),
            "--vectors": (args.vectors, (".parquet", ".geoparquet")),
        },
    )
    spec = raster_args.spec_from_args(args)  # gt has no --channels: the SD overlay is a skeleton
    poses = raster_args.canonical_cities(pose_args.required_poses(args), args.cities)
    hdmap = load_hdmap(_hd_source(args, poses.unique_cities()))
    known = set(poses.unique_cities())
    if hdmap.city and known and known != {hdmap.city}:
        raise ConfigError(f"the samples are in {', '.join(sorted(known))} but the HD map is of {hdmap.city!r}")
    n, (height, width) = len(poses), spec.grid.shape
    if args.vectors and not (args.out or args.instances or args.directions or args.png):
        return _vectors_only(args, hdmap, poses, spec.grid)
    shapes = {
        args.out: ((n, len(CLASSES), height, width), np.uint8),
        args.instances: ((n, len(CLASSES), height, width), np.int32),
        args.directions: ((n, spec.n_direction_classes + 1, height, width), np.uint8),
    }
    sample = hd_sample_bytes(spec.grid, bool(args.instances), bool(args.directions), spec.n_direction_classes)
    raster_args.check_job_size(
        args,
        f"rasterising ground truth of {height} x {width} px samples",
        working_bytes(len(poses), sample, bool(args.png)),
        {path: npy_bytes(shape, dtype) for path, (shape, dtype) in shapes.items() if path},
    )
    sd = None
    if args.png and (args.sdmap or args.city):  # before anything is written: the overlay's store may be wrong
        stores = raster_args.stores_from_args(args, poses.unique_cities() or ([hdmap.city] if hdmap.city else []))
        sd = rasterize(next(iter(stores.values())), poses.poses[:PREVIEW_SAMPLES], spec=spec)
    with AtomicOutputs([args.out, args.instances, args.directions, args.png, args.vectors]) as staged:
        if args.vectors:
            _write_vectors(staged[args.vectors], args, hdmap, poses, spec.grid)
        arrays = {path: open_npy(staged[path], shape, dtype) for path, (shape, dtype) in shapes.items() if path}
        result = stream_hd_rasters(
            hdmap,
            poses.poses,
            spec,
            semantic=arrays.get(args.out),
            instances=arrays.get(args.instances),
            directions=arrays.get(args.directions),
            progress=raster_args.progress_from_args(args),
        )
        for path, array in arrays.items():
            close_npy(staged[path], array)
        del arrays  # the memory maps close before the rename
        if args.png:
            title = f"HD ground truth{' over SD prior' if sd is not None else ''}, {hdmap.city or ''}"
            first = poses.poses[:PREVIEW_SAMPLES]
            if sd is not None:
                save_raster_png(
                    staged[args.png],
                    sd,
                    first,
                    grid=spec.grid,
                    overlay=result.preview,
                    overlay_names=list(CLASSES),
                    title=title,
                )
            else:
                save_raster_png(staged[args.png], result.preview, first, grid=spec.grid, title=title)
    per_class = ", ".join(f"{name} {100 * share:.2f}%" for name, share in zip(CLASSES, result.class_share))
    print(
        f"{n} sample(s): ground truth {(n, len(CLASSES), height, width)} uint8 ({per_class} of pixels)"
        + (f" -> {args.out}" if args.out else "")
        + (f", {args.png}" if args.png else "")
        + (f", vectors {args.vectors}" if args.vectors else "")
    )
    return 0


def _write_vectors(path: Path, args: argparse.Namespace, hdmap: HDMap, poses: PoseSet, grid: EgoGrid) -> int:
    """Write the GT vector file of the poses to ``path``; returns its number of elements."""
    from sdprior.vectors import gt_vectors, write_vectors

    cities = dict(zip(poses.sample_ids, poses.cities)) if any(poses.cities) else hdmap.city
    frame = gt_vectors(hdmap, poses.poses, poses.sample_ids, grid, cities=cities, cities_file=args.cities)
    write_vectors(path, frame)
    return len(frame)


def _vectors_only(args: argparse.Namespace, hdmap: HDMap, poses: PoseSet, grid: EgoGrid) -> int:
    """``sdprior gt --vectors`` alone: no raster is drawn."""
    from sdprior.atomicio import AtomicOutputs

    with AtomicOutputs([args.vectors]) as staged:
        count = _write_vectors(staged[args.vectors], args, hdmap, poses, grid)
    print(f"{len(poses)} sample(s): {count} ground-truth element(s) -> {args.vectors}")
    return 0
