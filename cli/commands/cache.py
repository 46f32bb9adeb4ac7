"""``sdprior cache``: rasterise every sample of a dataset into a training cache; ``sdprior cache verify``.

Build:  sdprior cache (--sdmap STORE... | --city NAME...)
        (--dataroot D [--version V] [--split NAME | --scenes FILE] | --av2-root DIR | --poses FILE |
        --lane-poses M) --out CACHE_DIR [--hdmap SRC|auto [--instances] [--directions]]
        [--lidar [--sweeps N] [--min-distance M]] [--cameras [NAME,...]]
        [--sd-vectors [--sd-tokens-cap N] [--sd-token-points K] [--sd-token-length M] [--sd-vectors-margin M]]
        [--range ...] [--res ...] [--channels ...] [--workers N] [--shard i/n]
Verify: sdprior cache verify CACHE_DIR [--repair [--workers N]]

--split NAME takes the samples of an official nuScenes split (train, val, test, mini_train, mini_val,
train_detect, train_track: the devkit's scene lists); scenes of the split the dataroot lacks are skipped
with a warning, none there is an error. --scenes FILE takes those of the scenes a file lists (one scene
name or token a line, # comments), e.g. a geographically disjoint split; each must be in the dataroot.
The manifest records the selection.

--lidar (with --dataroot or --av2-root) also records, per sample, what a loader needs to read that
sample's LiDAR points from the raw sweep files (lidar.parquet: files relative to the dataset root, a 4x4
transform and dt per sweep; CacheDataset's read_points(i) and ds[i]['points']); every sweep file is
checked to exist before anything is written. Rerunning a build with --lidar adds or replaces it.

--cameras [NAME,...] (with --dataroot or --av2-root; default all: nuScenes' six CAM_*, AV2's seven ring
cameras) records, per sample, each camera's image file (relative to the dataset root), intrinsic and
camera -> sample-ego transform (cameras.parquet; CacheDataset's read_cameras(i) and ds[i]['cameras']);
every image is checked to exist before anything is written. Rerunning a build with --cameras adds or
replaces it.

--sd-vectors also records every sample's SD-map pieces with their OSM attribute codes (sd_vectors.parquet:
ego frame of the recorded pose, kept to the patch grown by --sd-vectors-margin metres so that online pose
noise moves them exactly); CacheDataset's read_sd_tokens(i) and ds[i]['sd_points'], ['sd_attributes'],
['sd_mask'] give the sample's tokens (--sd-token-points per token, at most --sd-token-length metres of road
each, padded to --sd-tokens-cap). The stores must carry the OSM attribute columns. Rerunning a build with
--sd-vectors adds or replaces it.

A cache belongs to one configuration: a build of another into the same CACHE_DIR is refused at once.
Builds of the same configuration (the same command twice, or --shard i/n jobs of a cluster) share the
work chunk by chunk. Rerunning a build verifies every chunk (size, sha256, dtype, shape) and rebuilds
exactly the missing or damaged ones; 'verify' reports them (one stderr line per bad chunk, exit 1),
'verify --repair' rebuilds them from the stores, maps and samples the cache records.

Before it writes anything a build checks that its stores and HD maps are of the samples' cities and
cover them, and refuses jobs over --max-samples, over the free disk (or --max-disk-gb) or over the
available memory (or --max-memory-gb), with the estimate in the message.
"""

from __future__ import annotations

import argparse
import json
import sys

from sdprior.cache.config import DEFAULT_CHUNK_SIZE
from sdprior.cache.resources import DEFAULT_MAX_SAMPLES
from sdprior.cache.sd_vectors import DEFAULT_MARGIN_M
from sdprior.errors import ConfigError
from sdprior.vectors.sd import DEFAULT_MAX_LENGTH_M, DEFAULT_TOKEN_CAP, DEFAULT_TOKEN_POINTS

from .. import raster_args

#: library parameters of this command's messages -> its flags (``split`` is left as the word it is)
PARAMETER_FLAGS = {
    "scenes_file": "--scenes",
    "sweeps": "--sweeps",
    "min_distance": "--min-distance",
    "cameras": "--cameras",
    "sd_vectors_margin": "--sd-vectors-margin",
    "sd_token_points": "--sd-token-points",
    "sd_token_length": "--sd-token-length",
    "sd_tokens_cap": "--sd-tokens-cap",
}

HELP = "build (or verify) a training cache of SD priors and HD ground truth"
DESCRIPTION = __doc__.split("\n\n", 1)[1] if __doc__ else None
FORMATTER_CLASS = argparse.RawDescriptionHelpFormatter

#: build options that 'cache verify' does not take (dest -> flag)
_BUILD_ONLY = {
    "out": "--out",
    "sdmap": "--sdmap",
    "city": "--city",
    "dataroot": "--dataroot",
    "av2_root": "--av2-root",
    "poses": "--poses",
    "lane_poses": "--lane-poses",
    "split": "--split",
    "scenes": "--scenes",
    "hdmap": "--hdmap",
    "lidar": "--lidar",
    "cameras": "--cameras",
    "sd_vectors": "--sd-vectors",
    "sd_tokens_cap": "--sd-tokens-cap",
    "sd_token_points": "--sd-token-points",
    "sd_token_length": "--sd-token-length",
    "sd_vectors_margin": "--sd-vectors-margin",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", nargs="?", choices=["verify"], help="'verify' checks every chunk of CACHE_DIR")
    parser.add_argument("cache_dir", nargs="?", metavar="CACHE_DIR", help="(verify) the cache to check")
    parser.add_argument(
        "--repair",
        nargs="?",
        const=True,
        default=False,
        metavar="CACHE_DIR",
        help="(verify) rebuild the missing and damaged chunks from the stores, HD maps and samples the cache "
        "records ('verify --repair CACHE_DIR' or 'verify CACHE_DIR --repair')",
    )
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
    scenes = parser.add_argument_group("nuScenes scenes (with --dataroot)").add_mutually_exclusive_group()
    scenes.add_argument(
        "--split",
        metavar="NAME",
        help="only the samples of an official nuScenes split: train, val, test, mini_train, mini_val, "
        "train_detect, train_track (scenes the dataroot lacks are skipped with a warning)",
    )
    scenes.add_argument(
        "--scenes",
        metavar="FILE",
        help="only the samples of the scenes FILE lists: one scene name or token a line, blank lines and "
        "# comments ignored (any other split, e.g. a geographically disjoint one)",
    )
    parser.add_argument(
        "--stride", type=int, default=1, metavar="K", help="with --av2-root: keep every K-th pose (default 1)"
    )
    hd = parser.add_argument_group("HD targets")
    hd.add_argument(
        "--hdmap",
        metavar="SRC",
        help="also cache HD ground truth: a nuScenes map-expansion JSON or AV2 log dir, or 'auto' "
        "(nuScenes: <dataroot>/maps/expansion/<location>.json; AV2: each log's own map); it must be of "
        "the samples' city and cover them",
    )
    hd.add_argument(
        "--instances", action="store_true", help="also cache (3, H, W) instance ids per sample (uint16; needs --hdmap)"
    )
    hd.add_argument(
        "--directions",
        action="store_true",
        help="also cache (37, H, W) HDMapNet direction masks per sample (bit-packed on disk; needs --hdmap)",
    )
    lidar = parser.add_argument_group("LiDAR (with --dataroot or --av2-root)")
    lidar.add_argument(
        "--lidar",
        action="store_true",
        help="also record each sample's LiDAR sweeps (files, transforms, dt: lidar.parquet) so training "
        "reads the points from the dataset root",
    )
    lidar.add_argument(
        "--sweeps",
        type=int,
        metavar="N",
        help="sweeps per sample, the sample's own and N-1 earlier ones (default 3 for nuScenes, 1 for AV2)",
    )
    lidar.add_argument(
        "--min-distance",
        type=float,
        default=2.2,
        metavar="M",
        help="drop points with |x| < M and |y| < M in the sensor frame (the ego vehicle; default 2.2 m)",
    )
    cameras = parser.add_argument_group("cameras (with --dataroot or --av2-root)")
    cameras.add_argument(
        "--cameras",
        nargs="?",
        const="all",
        metavar="NAME,...",
        help="also record each sample's camera images and calibrations (cameras.parquet) so training reads "
        "the images from the dataset root; default all cameras (nuScenes' six, AV2's seven ring cameras)",
    )
    sd_vectors = parser.add_argument_group("SD vectors (polyline tokens with OSM attributes)")
    sd_vectors.add_argument(
        "--sd-vectors",
        action="store_true",
        help="also record each sample's SD-map pieces and attribute codes (sd_vectors.parquet) for token inputs",
    )
    sd_vectors.add_argument(
        "--sd-tokens-cap",
        type=int,
        metavar="N",
        help=f"tokens per sample, padded to it; more are dropped, the farthest first (default {DEFAULT_TOKEN_CAP})",
    )
    sd_vectors.add_argument(
        "--sd-token-points",
        type=int,
        metavar="K",
        help=f"points per token, evenly spaced by arc length (default {DEFAULT_TOKEN_POINTS}, SMERF's)",
    )
    sd_vectors.add_argument(
        "--sd-token-length",
        type=float,
        metavar="M",
        help=f"longest stretch of road one token covers, metres; longer pieces are split (default {DEFAULT_MAX_LENGTH_M:g})",
    )
    sd_vectors.add_argument(
        "--sd-vectors-margin",
        type=float,
        metavar="M",
        help=f"keep pieces this far beyond the patch, metres, for online pose noise (default {DEFAULT_MARGIN_M:g})",
    )
    parser.add_argument("--out", metavar="CACHE_DIR", help="cache directory to create, resume or repair")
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
        "--shard",
        default="0/1",
        metavar="i/n",
        help="build only chunks c with c %% n == i (shards of one configuration may run at once)",
    )
    limits = parser.add_argument_group("resource limits (checked before anything is written)")
    limits.add_argument(
        "--max-samples",
        type=int,
        default=DEFAULT_MAX_SAMPLES,
        metavar="N",
        help=f"refuse a job of more samples (default {DEFAULT_MAX_SAMPLES:,}); raise it if you mean it",
    )
    limits.add_argument(
        "--max-disk-gb",
        type=float,
        metavar="GB",
        help="allow the cache this much disk (default: the free space of the --out filesystem, less 5%% "
        "and 256 MB); give it to build beyond what the free space looks like",
    )
    limits.add_argument(
        "--max-memory-gb",
        type=float,
        metavar="GB",
        help="allow the workers this much memory (default: the memory available now)",
    )


def run(args: argparse.Namespace) -> int:
    if args.action == "verify":
        return _verify(args)
    from sdprior.cache import CacheConfig, build_cache, check_cache_target, check_shard, select_samples

    if args.cache_dir:
        raise ConfigError(f"unexpected {args.cache_dir!r}: the cache directory of a build is --out CACHE_DIR")
    if args.repair:
        raise ConfigError("--repair goes with 'sdprior cache verify CACHE_DIR'")
    if not args.out:
        raise ConfigError("give --out CACHE_DIR")
    shard = check_shard(args.shard)
    check_cache_target(args.out)  # before reading any dataset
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
        max_samples=args.max_samples,
        split=args.split,
        scenes_file=args.scenes,
    )
    samples = raster_args.canonical_cities(selected.samples, args.cities)
    stores = raster_args.stores_from_args(args, samples.unique_cities())
    lidar = None
    if args.lidar:
        from sdprior.cache.lidar import lidar_recipes

        lidar = lidar_recipes(selected, args.sweeps, args.min_distance)  # every sweep file checked, nothing written
    elif args.sweeps is not None:
        raise ConfigError("--sweeps goes with --lidar")
    sd_vectors = _sd_vectors(args, samples, stores, config)  # every store checked, nothing written
    camera_records = None
    if args.cameras is not None:
        from sdprior.cache.cameras import camera_records as records_of

        camera_records = records_of(selected, args.cameras)  # every image checked, nothing written
    summary = build_cache(
        args.out,
        samples,
        stores,
        config,
        hd_sources=selected.hd_sources,
        workers=args.workers,
        shard=shard,
        max_samples=args.max_samples,
        max_disk_gb=args.max_disk_gb,
        max_memory_gb=args.max_memory_gb,
        selection=selected.selection,
    )
    lidar_note = ""
    if lidar is not None:
        from sdprior.cache import read_manifest
        from sdprior.cache.lidar import describe, write_lidar

        path = write_lidar(args.out, lidar, read_manifest(args.out)["samples_sha256"])
        lidar_note = f"; LiDAR: {describe(lidar)} under {lidar.root} ({path.stat().st_size:,} bytes)"
    if camera_records is not None:
        from sdprior.cache import read_manifest
        from sdprior.cache.cameras import describe as describe_cameras
        from sdprior.cache.cameras import write_cameras

        path = write_cameras(args.out, camera_records, read_manifest(args.out)["samples_sha256"])
        lidar_note += (
            f"; cameras: {describe_cameras(camera_records)} under {camera_records.root} ({path.stat().st_size:,} bytes)"
        )
    if sd_vectors is not None:
        from sdprior.cache import read_manifest
        from sdprior.cache.sd_vectors import describe as describe_sd_vectors
        from sdprior.cache.sd_vectors import write_sd_vectors

        path = write_sd_vectors(args.out, sd_vectors, read_manifest(args.out)["samples_sha256"])
        lidar_note += f"; SD vectors: {describe_sd_vectors(sd_vectors)} ({path.stat().st_size:,} bytes)"
    chosen = selected.selection or {}
    scenes = ""
    if chosen.get("scenes") is not None:
        by = f"split {chosen['split']!r}" if chosen.get("split") else args.scenes
        n = len(chosen["scenes"])
        scenes = f" of {n} scene{'s' if n != 1 else ''} ({by})"
    print(
        f"{args.out}: {summary['samples']} samples{scenes} in {summary['chunks']} chunks; shard {summary['shard']}: "
        f"built {summary['built']}, already done {summary['skipped']}{lidar_note}"
    )
    return 0


def _sd_vectors(args: argparse.Namespace, samples, stores, config):  # -> CacheSDVectors | None
    """The SD vectors of --sd-vectors (``None`` without it; its companions alone are an error)."""
    tuning = {
        "--sd-tokens-cap": args.sd_tokens_cap,
        "--sd-token-points": args.sd_token_points,
        "--sd-token-length": args.sd_token_length,
        "--sd-vectors-margin": args.sd_vectors_margin,
    }
    if not args.sd_vectors:
        given = [flag for flag, value in tuning.items() if value is not None]
        if given:
            raise ConfigError(f"{', '.join(given)} go(es) with --sd-vectors")
        return None
    from sdprior.cache.sd_vectors import TokenSettings, sd_vectors_of

    tokens = TokenSettings(
        DEFAULT_TOKEN_POINTS if args.sd_token_points is None else args.sd_token_points,
        DEFAULT_MAX_LENGTH_M if args.sd_token_length is None else args.sd_token_length,
        DEFAULT_TOKEN_CAP if args.sd_tokens_cap is None else args.sd_tokens_cap,
    )
    margin = DEFAULT_MARGIN_M if args.sd_vectors_margin is None else args.sd_vectors_margin
    return sd_vectors_of(samples.poses, samples.cities, stores, config.spec.grid, config.noise, margin, tokens)


def _verify(args: argparse.Namespace) -> int:
    from sdprior.cache import repair_cache, verify_cache

    if isinstance(args.repair, str):  # 'verify --repair CACHE_DIR'
        if args.cache_dir:
            raise ConfigError(f"give one cache directory, not {args.repair!r} and {args.cache_dir!r}")
        args.cache_dir, args.repair = args.repair, True
    if not args.cache_dir:
        raise ConfigError("usage: sdprior cache verify CACHE_DIR")
    given = [flag for dest, flag in _BUILD_ONLY.items() if getattr(args, dest, None)]
    if given:
        raise ConfigError(
            f"'cache verify' takes CACHE_DIR (and --repair, --workers), not {', '.join(given)}; "
            "to resume or repair a build, rerun the build command"
        )
    if args.repair:
        summary = repair_cache(
            args.cache_dir, workers=args.workers, max_disk_gb=args.max_disk_gb, max_memory_gb=args.max_memory_gb
        )
        print(f"{args.cache_dir}: rebuilt {summary['built']} of {summary['chunks']} chunks")
    report = verify_cache(args.cache_dir)
    n_bad = len({c["chunk"] for c in report["corrupt"]})
    if not (report["missing"] or report["corrupt"] or report["problems"]):
        print(f"{args.cache_dir}: all {report['chunks']} chunks OK")
        return 0
    print(json.dumps(report, indent=2))
    for problem in report["problems"]:
        print(f"sdprior: {args.cache_dir}: {problem}", file=sys.stderr)
    by_chunk: dict[int, list[str]] = {
        c: ["completion record missing (not built, or interrupted)"] for c in report["missing"]
    }
    for item in report["corrupt"]:
        by_chunk.setdefault(item["chunk"], []).append(
            f"{item['array']}: {item['problem']}" if item["array"] else item["problem"]
        )
    for chunk in sorted(by_chunk):
        print(f"sdprior: {args.cache_dir}: chunk {chunk}: {'; '.join(by_chunk[chunk])}", file=sys.stderr)
    index = f", {'; '.join(report['problems'])}" if report["problems"] else ""
    print(
        f"sdprior: {args.cache_dir}: {report['ok']} of {report['chunks']} chunks OK, {len(report['missing'])} missing, "
        f"{n_bad} corrupt{index}; rerun the build command (or 'sdprior cache verify --repair {args.cache_dir}') "
        "to rebuild exactly these",
        file=sys.stderr,
    )
    return 1
