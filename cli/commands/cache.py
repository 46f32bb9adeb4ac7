"""``sdprior cache``: rasterise every sample of a dataset into a training cache; ``sdprior cache verify``.

Build:  sdprior cache (--sdmap STORE... | --city NAME...) (--dataroot D [--version V] | --av2-root DIR |
        --poses FILE | --lane-poses M) --out CACHE_DIR [--hdmap SRC|auto] [--range ...] [--res ...] [--channels ...]
        [--workers N] [--shard i/n]
Verify: sdprior cache verify CACHE_DIR
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sdprior.errors import SdpriorError

from .. import raster_args


class CacheOptionError(SdpriorError):
    """Malformed ``sdprior cache`` options."""


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n, e.g. 0/4 (got {text!r})") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"need 0 <= i < n (got {text!r})")
    return i, n


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "cache",
        help="build (or verify) a training cache of SD priors and HD ground truth",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("action", nargs="?", choices=["verify"], help="'verify' checks every chunk of CACHE_DIR")
    parser.add_argument("cache_dir", nargs="?", metavar="CACHE_DIR", help="(verify) the cache to check")
    raster_args.add_sdmap_arguments(parser, multiple=True)
    source = parser.add_argument_group("samples").add_mutually_exclusive_group()
    source.add_argument("--dataroot", metavar="DIR", help="nuScenes dataroot: every sample of --version")
    source.add_argument(
        "--av2-root",
        metavar="DIR",
        help="Argoverse 2 split or dataset root: every lidar sweep of every log "
        "(every pose where a log has no sensors/lidar/)",
    )
    source.add_argument("--poses", metavar="FILE", help="pose file (.csv x,y,yaw_deg[,city][,sample_id] or .npy)")
    source.add_argument(
        "--lane-poses",
        type=float,
        metavar="M",
        help="poses sampled along the lanes of --hdmap SRC every M metres (lane heading; seeded by "
        "--seed): turns one HD map into thousands of patches",
    )
    parser.add_argument(
        "--version", dest="nuscenes_version", metavar="V", help="nuScenes version (default: the only one)"
    )
    parser.add_argument(
        "--stride", type=int, default=1, metavar="K", help="with --av2-root: keep every K-th pose (default 1)"
    )
    parser.add_argument(
        "--hdmap",
        metavar="SRC",
        help="also cache HD ground truth: a nuScenes map-expansion JSON or AV2 log dir, or 'auto' "
        "(nuScenes: <dataroot>/maps/expansion/<location>.json; AV2: each log's own map)",
    )
    parser.add_argument("--out", metavar="CACHE_DIR", help="cache directory to create or resume")
    raster_args.add_patch_arguments(parser)
    raster_args.add_sd_raster_arguments(parser)
    parser.add_argument("--chunk-size", type=int, default=256, metavar="N", help="samples per chunk file (default 256)")
    parser.add_argument("--workers", type=int, default=1, metavar="N", help="parallel worker processes (default 1)")
    parser.add_argument(
        "--shard", type=_shard, default=(0, 1), metavar="i/n", help="build only chunks c with c %% n == i"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.action == "verify":
        return _verify(args)
    if args.cache_dir:
        raise CacheOptionError(
            f"unexpected argument {args.cache_dir!r} (did you mean 'sdprior cache verify {args.cache_dir}'?)"
        )
    from sdprior.cache import CacheConfig, build_cache

    if not args.out:
        raise CacheOptionError("give --out CACHE_DIR")
    if args.workers < 1:
        raise CacheOptionError("--workers must be at least 1")
    samples, hd_sources = _samples(args)
    raster_args.canonical_cities(samples, args.cities)
    stores = raster_args.stores_from_args(args, samples.unique_cities())
    config = CacheConfig(
        range_m=tuple(args.range_m),
        resolution=args.resolution,
        thickness_px=args.thickness_px,
        thickness_m=args.thickness_m,
        channels=args.channels,
        noise_xy_m=args.noise_xy_m,
        noise_yaw_deg=args.noise_yaw_deg,
        seed=args.seed,
        chunk_size=args.chunk_size,
    )
    summary = build_cache(
        args.out, samples, stores, config, hd_sources=hd_sources, workers=args.workers, shard=args.shard
    )
    print(
        f"{args.out}: {summary['samples']} samples in {summary['chunks']} chunks; shard {summary['shard']}: "
        f"built {summary['built']}, already done {summary['skipped']}"
    )
    return 0


def _samples(args: argparse.Namespace):
    from sdprior.poses.poseset import PoseSet

    hd = args.hdmap
    if args.dataroot:
        from sdprior.poses.nuscenes import NuScenesPoses

        samples = NuScenesPoses(args.dataroot, args.nuscenes_version).pose_set()
        if hd == "auto":
            return samples, [str(Path(args.dataroot) / "maps" / "expansion" / f"{c}.json") for c in samples.cities]
    elif args.av2_root:
        from sdprior.poses.av2 import iter_av2_logs

        if args.stride < 1:
            raise CacheOptionError("--stride must be at least 1")
        parts, log_dirs = [], []
        for log in iter_av2_logs(args.av2_root):
            part = log.pose_set(_av2_sample_timestamps(log)[:: args.stride], tolerance_ns=AV2_POSE_TOLERANCE_NS)
            parts.append(part)
            log_dirs += [str(log.log_dir)] * len(part)
        samples = PoseSet.concatenate(parts)
        if hd == "auto":
            return samples, log_dirs
    elif args.lane_poses is not None:
        from sdprior.hdmap import load_hdmap, sample_lane_poses

        if not hd or hd == "auto":
            raise CacheOptionError("--lane-poses needs --hdmap SRC (the HD map whose lanes to sample)")
        if not args.lane_poses > 0:
            raise CacheOptionError("--lane-poses needs a positive spacing in metres")
        hdmap = load_hdmap(hd)
        poses = sample_lane_poses(hdmap, spacing_m=args.lane_poses, seed=args.seed)
        ids = [f"lane{i:06d}" for i in range(len(poses))]
        samples = PoseSet(poses, [hdmap.city] * len(poses), ids)
    elif args.poses:
        from sdprior.poses.generic import read_pose_file

        samples = read_pose_file(args.poses)
        if hd == "auto":
            raise CacheOptionError("--hdmap auto needs --dataroot or --av2-root; give the HD map of the poses")
    else:
        raise CacheOptionError("give the samples: --dataroot, --av2-root, --poses or --lane-poses")
    return samples, ([hd] * len(samples) if hd else None)


#: lidar sweeps are matched to the nearest ego pose within this tolerance (poses come at > 100 Hz)
AV2_POSE_TOLERANCE_NS = 50_000_000


def _av2_sample_timestamps(log):
    """The log's lidar sweep times (``sensors/lidar/<ns>.feather``, 10 Hz) when present, else every pose."""
    import numpy as np

    sweeps = sorted(int(p.stem) for p in (log.log_dir / "sensors" / "lidar").glob("*.feather") if p.stem.isdigit())
    return np.asarray(sweeps, dtype=np.int64) if sweeps else log.timestamps


def _verify(args: argparse.Namespace) -> int:
    from sdprior.cache import verify_cache

    if not args.cache_dir:
        raise CacheOptionError("usage: sdprior cache verify CACHE_DIR")
    report = verify_cache(args.cache_dir)
    if report["missing"] or report["corrupt"]:
        print(json.dumps(report, indent=2))
        print(
            f"{args.cache_dir}: {report['ok']} of {report['chunks']} chunks OK, {len(report['missing'])} missing, "
            f"{len({c['chunk'] for c in report['corrupt']})} corrupt; rerun the build command to repair"
        )
        return 1
    print(f"{args.cache_dir}: all {report['chunks']} chunks OK")
    return 0
