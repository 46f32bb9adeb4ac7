"""``sdprior cache``: rasterise every sample of a dataset into a training cache; ``sdprior cache verify``.

Build:  sdprior cache (--sdmap STORE... | --city NAME...) (--dataroot D [--version V] | --av2-root DIR |
        --poses FILE | --lane-poses M) --out CACHE_DIR [--hdmap SRC|auto [--instances] [--directions]]
        [--range ...] [--res ...] [--channels ...] [--workers N] [--shard i/n]
Verify: sdprior cache verify CACHE_DIR
"""

from __future__ import annotations

import argparse
import json

from sdprior.cache.config import DEFAULT_CHUNK_SIZE
from sdprior.errors import ConfigError

from .. import raster_args


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n, e.g. 0/4 (got {text!r})") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"need 0 <= i < n (got {text!r})")
    return i, n


HELP = "build (or verify) a training cache of SD priors and HD ground truth"
DESCRIPTION = __doc__.split("\n\n", 1)[1] if __doc__ else None
FORMATTER_CLASS = argparse.RawDescriptionHelpFormatter


def add_arguments(parser: argparse.ArgumentParser) -> None:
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
    hd = parser.add_argument_group("HD targets")
    hd.add_argument(
        "--hdmap",
        metavar="SRC",
        help="also cache HD ground truth: a nuScenes map-expansion JSON or AV2 log dir, or 'auto' "
        "(nuScenes: <dataroot>/maps/expansion/<location>.json; AV2: each log's own map)",
    )
    hd.add_argument(
        "--instances", action="store_true", help="also cache (3, H, W) instance ids per sample (uint16; needs --hdmap)"
    )
    hd.add_argument(
        "--directions",
        action="store_true",
        help="also cache (37, H, W) HDMapNet direction masks per sample (bit-packed on disk; needs --hdmap)",
    )
    parser.add_argument("--out", metavar="CACHE_DIR", help="cache directory to create or resume")
    raster_args.add_patch_arguments(parser)
    raster_args.add_sd_raster_arguments(parser)
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=DEFAULT_CHUNK_SIZE,
        metavar="N",
        help=f"samples per chunk file (default {DEFAULT_CHUNK_SIZE})",
    )
    parser.add_argument("--workers", type=int, default=1, metavar="N", help="parallel worker processes (default 1)")
    parser.add_argument(
        "--shard", type=_shard, default=(0, 1), metavar="i/n", help="build only chunks c with c %% n == i"
    )


def run(args: argparse.Namespace) -> int:
    if args.action == "verify":
        return _verify(args)
    from sdprior.cache import CacheConfig, build_cache, select_samples

    if not args.out:
        raise ConfigError("give --out CACHE_DIR")
    config = CacheConfig.make(
        range_m=args.range_m,
        resolution=args.resolution,
        thickness_px=args.thickness_px,
        thickness_m=args.thickness_m,
        channels=args.channels,
        noise_xy_m=args.noise_xy_m,
        noise_yaw_deg=args.noise_yaw_deg,
        seed=args.seed,
        chunk_size=args.chunk_size,
        instances=args.instances,
        directions=args.directions,
    )
    selected = select_samples(
        dataroot=args.dataroot,
        version=args.nuscenes_version,
        av2_root=args.av2_root,
        stride=args.stride,
        pose_file=args.poses,
        lane_spacing_m=args.lane_poses,
        hdmap=args.hdmap,
        seed=args.seed,
    )
    samples = raster_args.canonical_cities(selected.samples, args.cities)
    stores = raster_args.stores_from_args(args, samples.unique_cities())
    summary = build_cache(
        args.out, samples, stores, config, hd_sources=selected.hd_sources, workers=args.workers, shard=args.shard
    )
    print(
        f"{args.out}: {summary['samples']} samples in {summary['chunks']} chunks; shard {summary['shard']}: "
        f"built {summary['built']}, already done {summary['skipped']}"
    )
    return 0


def _verify(args: argparse.Namespace) -> int:
    from sdprior.cache import verify_cache

    if not args.cache_dir:
        raise ConfigError("usage: sdprior cache verify CACHE_DIR")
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
