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
from pathlib import Path
from typing import Any

from sdprior.errors import ConfigError

from .. import raster_args, sensor_args

HELP = "read one sample's LiDAR sweeps (nuScenes or Argoverse 2) into its ego frame: .npy and a PNG"
DESCRIPTION = __doc__.split("\n\n", 1)[1] if __doc__ else None
FORMATTER_CLASS = argparse.RawDescriptionHelpFormatter
PARAMETER_FLAGS = {"sweeps": "--sweeps", "min_distance": "--min-distance", "timestamp_ns": "--timestamp"}

#: the PNG's patch, HDMapNet's / P-MapNet's 60 x 30 m at 0.15 m
PNG_RANGE_M, PNG_RESOLUTION_M = (60.0, 30.0), 0.15


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sensor_args.add_sample_arguments(parser, "Argoverse 2 sweep timestamp, nanoseconds")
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
    sensor_args.add_map_arguments(parser)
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

    choice = sensor_args.chosen_sample(args)
    if choice.token is not None:
        sweeps = DEFAULT_NUSCENES_SWEEPS if args.sweeps is None else args.sweeps
        tables = NuScenesSensorTables(args.dataroot, args.nuscenes_version)
        recipe = nuscenes_recipe(tables, choice.token, sweeps, args.min_distance)
        points = read_recipe(recipe, tables.dataroot)
        sample = sensor_args.nuscenes_sample(args, tables.dataroot, tables.version, choice.token)
    else:
        assert choice.stamp is not None
        sweeps = DEFAULT_AV2_SWEEPS if args.sweeps is None else args.sweeps
        recipe = av2_recipe(args.av2_log, choice.stamp, sweeps, args.min_distance)
        points = read_recipe(recipe, args.av2_log)
        sample = sensor_args.av2_sample(args, choice.stamp, id_chars=8)
    return points, {**sample, "sweeps": recipe.sweeps}


def _picture(args: argparse.Namespace, path: Path, points: Any, sample: dict[str, Any], spec: Any) -> str:
    """Draw the PNG; returns the note for the summary line (maps drawn, points-on-road figures)."""
    import numpy as np

    from sdprior.raster.points import save_points_png

    grid, pose = spec.grid, np.asarray(sample["pose"], dtype=np.float64)
    maps = sensor_args.picture_maps(args, sample, pose, spec)
    agreement = None
    if maps.hdmap is not None and maps.hdmap.drivable_area is not None:
        from sdprior.sensors.agreement import road_agreement

        agreement = road_agreement(points, maps.hdmap.drivable_area, pose, grid)
    save_points_png(
        path,
        points,
        grid,
        hd=maps.hd_raster,
        sd=maps.sd_raster,
        colour_by=args.colour_by,
        title=f"LiDAR {sample['short']}: {sample['sweeps']} sweep(s), {len(points):,} points",
        label=sensor_args.pose_label(sample["city"], pose, grid),
    )
    note = f" [{'; '.join(maps.notes)}]"
    if agreement is not None:
        note += (
            f"; in the drivable area: {100 * agreement.ground_on_road:.1f}% of {agreement.ground_points:,} ground "
            f"points, {100 * agreement.elevated_on_road:.1f}% of {agreement.elevated_points:,} elevated points "
            + (f"(contrast {agreement.contrast:.2f})" if agreement.elevated_on_road > 0 else "(contrast n/a)")
        )
    return note
