"""``sdprior lidar``: one sample's LiDAR sweeps in its ego frame, as an (N, 5) .npy and a bird's-eye PNG.

    sdprior lidar (--dataroot DIR [--version V] --token SAMPLE_TOKEN | --av2-log LOG_DIR --timestamp NS)
                  [--sweeps N] [--min-distance M] --out POINTS.npy [--png FILE.png]
                  [--colour-by height|intensity] [--hdmap SRC|auto|none] [--sdmap STORE | --city NAME | --no-sd]
                  [--range XxY] [--res M] [--thickness PX]

POINTS.npy: float32 (N, 5) = x, y, z (metres, the sample's ego frame: x forward, y left, z up),
intensity (0..255), dt (t_sample - t_sweep, seconds); the sample's own sweep first. nuScenes: the
key-frame LIDAR_TOP sweep and the sweeps before it (default 3 in all, as HDMapNet), each mapped
sensor -> ego -> global -> the key frame's ego. Argoverse 2: sensors/lidar/<NS>.feather and the earlier
sweeps of the log (default 1), chained through city_SE3_egovehicle.feather. --min-distance drops points
with |x| < M and |y| < M in the sensor frame (the ego vehicle; default 2.2 m).

The PNG shows the points in the HDMapNet patch layout (forward to the right, left up), coloured by
height or intensity, with the HD ground truth (--hdmap auto: nuScenes <dataroot>/maps/expansion/
<location>.json where it exists, an AV2 log's own map) and the SD prior (--sdmap / --city, default the
sample city's store where one exists) drawn over them; the command prints how many ground and elevated
points fall in the map's drivable area (a map that lines up puts far more ground than elevated points there).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sdprior.errors import ConfigError, SdpriorError, first_line

from .. import raster_args

HELP = "read one sample's LiDAR sweeps (nuScenes or Argoverse 2) into its ego frame: .npy and a PNG"
DESCRIPTION = __doc__.split("\n\n", 1)[1] if __doc__ else None
FORMATTER_CLASS = argparse.RawDescriptionHelpFormatter
PARAMETER_FLAGS = {"sweeps": "--sweeps", "min_distance": "--min-distance", "timestamp_ns": "--timestamp"}

#: the PNG's patch, HDMapNet's / P-MapNet's 60 x 30 m at 0.15 m
PNG_RANGE_M, PNG_RESOLUTION_M = (60.0, 30.0), 0.15


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sample = parser.add_argument_group("sample (one of)")
    sample.add_argument("--dataroot", metavar="DIR", help="nuScenes dataroot (with --token)")
    sample.add_argument(
        "--version", dest="nuscenes_version", metavar="V", help="nuScenes version (default: the only one)"
    )
    sample.add_argument("--token", metavar="SAMPLE_TOKEN", help="nuScenes sample token")
    sample.add_argument("--av2-log", metavar="LOG_DIR", help="Argoverse 2 log directory (with --timestamp)")
    sample.add_argument("--timestamp", metavar="NS", help="Argoverse 2 sweep timestamp, nanoseconds")
    sweeps = parser.add_argument_group("sweeps")
    sweeps.add_argument(
        "--sweeps", type=int, metavar="N", help="sweeps: the sample's own and N-1 earlier (default 3 nuScenes, 1 AV2)"
    )
    sweeps.add_argument(
        "--min-distance",
        type=float,
        default=2.2,
        metavar="M",
        help="drop points with |x| < M and |y| < M in the sensor frame (default 2.2 m)",
    )
    out = parser.add_argument_group("output", "written together, or not at all when the command fails")
    out.add_argument("--out", metavar="POINTS.npy", help="write the (N, 5) float32 points here")
    out.add_argument("--png", metavar="FILE.png", help="write a bird's-eye picture of the points here")
    out.add_argument(
        "--colour-by", choices=("height", "intensity"), default="height", help="colour of the points (default height)"
    )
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
    patch = parser.add_argument_group("PNG patch")
    raster_args.add_range_argument(
        patch, f"patch length forward x width sideways, metres (default {PNG_RANGE_M[0]:g}x{PNG_RANGE_M[1]:g})"
    )
    patch.set_defaults(range_m=PNG_RANGE_M)
    patch.add_argument(
        "--res", dest="resolution", type=float, default=PNG_RESOLUTION_M, metavar="M", help="metres per pixel (0.15)"
    )
    patch.add_argument("--thickness", dest="thickness_px", type=int, default=2, metavar="PX", help="map line px (2)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sdprior.atomicio import AtomicOutputs
    from sdprior.grid import RasterSpec

    if not args.out:
        raise ConfigError("give --out POINTS.npy")
    raster_args.check_outputs(args, {"--out": (args.out, raster_args.NPY), "--png": (args.png, raster_args.PNG)})
    spec = RasterSpec.make(args.range_m, args.resolution, args.thickness_px) if args.png else None
    points, sample = _read(args)
    with AtomicOutputs([args.out, args.png]) as staged:
        with open(staged[args.out], "wb") as fh:
            np.save(fh, points, allow_pickle=False)
        note = ""
        if args.png:
            assert spec is not None
            note = _picture(args, staged[args.png], points, sample, spec)
    dts = np.unique(points[:, 4]) if len(points) else np.zeros(0)
    print(
        f"{sample['name']}: {len(points):,} points from {sample['sweeps']} sweep(s) (dt {_span(dts)} s) -> {args.out}"
        + (f", {args.png}" if args.png else "")
        + note
    )
    return 0


def _span(values: Any) -> str:
    return f"{float(values.min()):.3f}..{float(values.max()):.3f}" if len(values) else "none"


def _read(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """(points, what the picture needs: name, sweeps, pose, city, dataset, hd source)."""
    from sdprior.sensors.lidar import (
        DEFAULT_AV2_SWEEPS,
        DEFAULT_NUSCENES_SWEEPS,
        av2_recipe,
        nuscenes_recipe,
    )
    from sdprior.sensors.nuscenes_tables import NuScenesSensorTables
    from sdprior.sensors.recipe import read_recipe

    nusc, av2 = args.dataroot is not None, args.av2_log is not None
    if nusc == av2:
        raise ConfigError("give one sample: --dataroot DIR --token T, or --av2-log DIR --timestamp NS")
    if nusc:
        if args.av2_log or args.timestamp:
            raise ConfigError("--timestamp goes with --av2-log, not --dataroot")
        if not args.token:
            raise ConfigError("--dataroot needs --token SAMPLE_TOKEN")
        from sdprior.poses.nuscenes import NuScenesPoses

        sweeps = DEFAULT_NUSCENES_SWEEPS if args.sweeps is None else args.sweeps
        tables = NuScenesSensorTables(args.dataroot, args.nuscenes_version)
        recipe = nuscenes_recipe(tables, args.token.strip(), sweeps, args.min_distance)
        points = read_recipe(recipe, tables.dataroot)
        pose, city = NuScenesPoses(tables.dataroot, tables.version).pose(args.token.strip())
        hd = None
        if args.hdmap == "auto":
            from sdprior.hdmap.nuscenes import map_expansion_dir

            candidate = map_expansion_dir(tables.dataroot) / f"{city}.json"
            hd = str(candidate) if candidate.is_file() else None
        name = f"nuScenes sample {args.token.strip()}"
        short = f"nuScenes {args.token.strip()[:12]}"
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

        sweeps = DEFAULT_AV2_SWEEPS if args.sweeps is None else args.sweeps
        recipe = av2_recipe(args.av2_log, stamp, sweeps, args.min_distance)
        points = read_recipe(recipe, args.av2_log)
        log = AV2Log(args.av2_log)
        pose, city = log.pose_at(stamp), log.city
        hd = str(log.log_dir) if args.hdmap == "auto" else None
        name = f"Argoverse 2 log {log.log_id} @ {stamp}"
        short = f"AV2 {log.log_id[:8]} @ {stamp}"
    if args.hdmap not in ("auto", "none"):
        hd = args.hdmap
    return points, {"name": name, "short": short, "sweeps": recipe.sweeps, "pose": pose, "city": city, "hd": hd}


def _picture(args: argparse.Namespace, path: Path, points: Any, sample: dict[str, Any], spec: Any) -> str:
    """Draw the PNG; returns the note for the summary line (maps drawn, points-on-road figures)."""
    import numpy as np

    from sdprior.raster.points import save_points_png

    grid, pose = spec.grid, np.asarray(sample["pose"], dtype=np.float64)
    hd_raster, notes = None, []
    agreement = None
    if sample["hd"] is not None:
        from sdprior.hdmap import load_hdmap
        from sdprior.raster.hd import rasterize_hdmap
        from sdprior.sensors.agreement import road_agreement

        hdmap = load_hdmap(sample["hd"])
        hd_raster = rasterize_hdmap(hdmap, pose[None], spec=spec).semantic[0]
        notes.append(f"HD map {Path(sample['hd']).name}")
        if hdmap.drivable_area is not None:
            agreement = road_agreement(points, hdmap.drivable_area, pose, grid)
    else:
        notes.append("no HD map")
    sd_raster = None
    if not args.no_sd:
        sd_raster, sd_note = _sd(args, sample, pose, spec)
        notes.append(sd_note)
    x, y, yaw = pose
    save_points_png(
        path,
        points,
        grid,
        hd=hd_raster,
        sd=sd_raster,
        colour_by=args.colour_by,
        title=f"LiDAR {sample['short']}: {sample['sweeps']} sweep(s), {len(points):,} points",
        label=f"{sample['city']}  pose x={x:.1f} m  y={y:.1f} m  yaw={yaw:.1f} deg   "
        f"{grid.range_x:g} x {grid.range_y:g} m @ {grid.resolution:g} m/px",
    )
    note = f" [{'; '.join(notes)}]"
    if agreement is not None:
        note += (
            f"; in the drivable area: {100 * agreement.ground_on_road:.1f}% of {agreement.ground_points:,} ground "
            f"points, {100 * agreement.elevated_on_road:.1f}% of {agreement.elevated_points:,} elevated points "
            + (f"(contrast {agreement.contrast:.2f})" if agreement.elevated_on_road > 0 else "(contrast n/a)")
        )
    return note


def _sd(args: argparse.Namespace, sample: dict[str, Any], pose: Any, spec: Any) -> tuple[Any, str]:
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
