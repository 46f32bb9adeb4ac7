"""Ego-pose options shared by ``sdprior rasterize``, ``sdprior gt`` and ``sdprior cache``.

One source of poses, chosen by exactly one of::

    --pose X,Y,YAW            (repeatable; city frame metres, yaw degrees CCW from east;
                               write --pose=-5,3,90 when X is negative)
    --poses FILE              (.csv with header x,y,yaw_deg[,city][,sample_id], or .npy of shape (N, 3))
    --dataroot DIR            (nuScenes; with --token T (repeatable) or --all-samples; --version V)
    --av2-log DIR             (Argoverse 2 log; with --timestamp NS (repeatable) or --all-timestamps)

:func:`poses_from_args` turns the parsed options into a :class:`~sdprior.poses.PoseSet`; misuse raises
:class:`~sdprior.errors.PoseError` with a one-line message.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from sdprior.errors import PoseError
from sdprior.poses.check import yaw_error
from sdprior.poses.poseset import PoseSet, default_sample_ids

_NUSCENES_ONLY = (("nuscenes_version", "--version"), ("token", "--token"), ("all_samples", "--all-samples"))
_AV2_ONLY = (("timestamp", "--timestamp"), ("all_timestamps", "--all-timestamps"))


def add_pose_arguments(parser: argparse.ArgumentParser, required: bool = True) -> argparse._ArgumentGroup:
    """Add the pose-source options (see the module docstring) to ``parser``; returns their group."""
    group = parser.add_argument_group(
        "ego poses", "one source of poses (city frame: x east, y north in metres; yaw in degrees CCW from east)"
    )
    source = group.add_mutually_exclusive_group(required=required)
    source.add_argument(
        "--pose",
        action="append",
        metavar="X,Y,YAW",
        help="one pose (repeatable); write --pose=-5,3,90 when X is negative",
    )
    source.add_argument(
        "--poses", metavar="FILE", help="pose file: .csv (x,y,yaw_deg[,city][,sample_id]) or .npy (N x 3)"
    )
    source.add_argument(
        "--dataroot", metavar="DIR", help="nuScenes dataroot (LIDAR_TOP key-frame ego pose of each sample)"
    )
    source.add_argument("--av2-log", metavar="DIR", help="Argoverse 2 log directory (city_SE3_egovehicle.feather)")
    group.add_argument(
        "--version",
        dest="nuscenes_version",
        metavar="V",
        help="nuScenes version under --dataroot, e.g. v1.0-trainval (default: the only one there)",
    )
    group.add_argument("--token", action="append", metavar="T", help="nuScenes sample token (repeatable)")
    group.add_argument(
        "--all-samples", action="store_true", help="every sample of the nuScenes version, in scene order"
    )
    group.add_argument(
        "--timestamp", action="append", metavar="NS", help="Argoverse 2 pose timestamp in ns (repeatable)"
    )
    group.add_argument("--all-timestamps", action="store_true", help="every pose of the Argoverse 2 log")
    return group


def poses_from_args(args: argparse.Namespace) -> PoseSet | None:
    """The poses the options select; ``None`` when no source was given (``required=False``)."""
    given = {name: getattr(args, name, None) for name in ("pose", "poses", "dataroot", "av2_log")}
    sources = [name for name, value in given.items() if value]
    if len(sources) > 1:
        flags = ", ".join("--" + s.replace("_", "-") for s in sources)
        raise PoseError(f"give one pose source, not several ({flags})")
    _check_companions(args, given["dataroot"], _NUSCENES_ONLY, "--dataroot")
    _check_companions(args, given["av2_log"], _AV2_ONLY, "--av2-log")
    if not sources:
        return None
    source = sources[0]
    if source == "pose":
        return _parse_pose_options(args.pose)
    if source == "poses":
        from sdprior.poses.generic import read_pose_file

        return read_pose_file(args.poses)
    if source == "dataroot":
        return _nuscenes_poses(args)
    return _av2_poses(args)


def required_poses(args: argparse.Namespace) -> PoseSet:
    """:func:`poses_from_args` for a command whose pose source is required (argparse has checked it)."""
    poses = poses_from_args(args)
    if poses is None:
        raise PoseError("give a pose source: --pose, --poses, --dataroot or --av2-log")
    return poses


def _check_companions(
    args: argparse.Namespace, owner: str | None, options: tuple[tuple[str, str], ...], flag: str
) -> None:
    if owner:
        return
    for name, option in options:
        if getattr(args, name, None):
            raise PoseError(f"{option} needs {flag}")


def parse_pose(text: str) -> tuple[float, float, float]:
    """``"X,Y,YAW"`` -> (x, y, yaw_deg); :class:`PoseError` for anything else."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    expected = "expected X,Y,YAW (three finite numbers: metres, metres, degrees)"
    if len(values) != 3:
        raise PoseError(f"--pose {text!r}: {expected}")
    x, y, yaw = values
    for label, value in (("x", x), ("y", y), ("yaw", yaw)):
        if not math.isfinite(value):
            raise PoseError(f"--pose {text!r}: {label} {value} is not finite; {expected}")
    problem = yaw_error(yaw)  # the library's bound on |yaw| (sdprior.poses.check), named with the option's text
    if problem:
        raise PoseError(f"--pose {text!r}: {problem}")
    return x, y, yaw


def _parse_pose_options(texts: list[str]) -> PoseSet:
    poses = np.array([parse_pose(text) for text in texts], dtype=np.float64).reshape(-1, 3)
    return PoseSet(poses, [None] * len(poses), default_sample_ids(len(poses)))


def _one_of(args: argparse.Namespace, listed: str, every: str, list_flag: str, every_flag: str, owner: str) -> None:
    if getattr(args, listed) and getattr(args, every):
        raise PoseError(f"give {list_flag} or {every_flag}, not both")
    if not getattr(args, listed) and not getattr(args, every):
        raise PoseError(f"{owner} needs {list_flag} (repeatable) or {every_flag}")


def _nuscenes_poses(args: argparse.Namespace) -> PoseSet:
    from sdprior.poses.nuscenes import NuScenesPoses

    _one_of(args, "token", "all_samples", "--token T", "--all-samples", "--dataroot")
    dataset = NuScenesPoses(args.dataroot, getattr(args, "nuscenes_version", None))
    return dataset.pose_set(None if args.all_samples else [t.strip() for t in args.token])


def _av2_poses(args: argparse.Namespace) -> PoseSet:
    from sdprior.poses.av2 import AV2Log

    _one_of(args, "timestamp", "all_timestamps", "--timestamp NS", "--all-timestamps", "--av2-log")
    timestamps = None
    if args.timestamp:
        timestamps = []
        for text in args.timestamp:
            try:
                timestamps.append(int(text.strip()))
            except ValueError:
                raise PoseError(f"--timestamp {text!r}: expected an integer number of nanoseconds") from None
    return AV2Log(args.av2_log).pose_set(timestamps)
