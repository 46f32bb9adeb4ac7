"""The shared pose options of the CLI: parsing, validation errors, every source end to end."""

from __future__ import annotations

import argparse
import csv

import numpy as np
import pytest
from conftest import AV2_LOG, NUSCENES_ROOT, one_line_message

from cli.pose_args import add_pose_arguments, parse_pose, poses_from_args
from sdprior.errors import DatasetError, PoseError, SdpriorError


def parse(argv: list[str], required: bool = True):
    parser = argparse.ArgumentParser(prog="t")
    add_pose_arguments(parser, required=required)
    return poses_from_args(parser.parse_args(argv))


def fixture_tokens() -> list[str]:
    with open(NUSCENES_ROOT / "fixture_poses.csv", newline="") as fh:
        return [row["sample_id"] for row in csv.DictReader(fh)]


def test_inline_poses_including_negative_numbers():
    poses = parse(["--pose", "1,2,3", "--pose=-5.5, -6e1 ,-90", "--pose", " 7 ,8,9"])
    np.testing.assert_array_equal(poses.poses, [[1, 2, 3], [-5.5, -60, -90], [7, 8, 9]])
    assert poses.cities == [None] * 3 and poses.sample_ids == ["pose0", "pose1", "pose2"]


@pytest.mark.parametrize("text", ["1,2", "1,2,3,4", "a,b,c", "1,2,nan", "", "1;2;3"])
def test_bad_pose_syntax(text):
    with pytest.raises(PoseError, match="expected X,Y,YAW") as info:
        parse([f"--pose={text}"])
    one_line_message(info)
    with pytest.raises(PoseError):
        parse_pose(text)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1,2,1e300", r"^--pose '1,2,1e300': yaw 1e\+300 degrees is out of range \(\|yaw\| <= 1,000,000; "),
        ("1,2,-1000000.5", r"yaw -1000000.5 degrees is out of range"),
        ("1,2,inf", r"^--pose '1,2,inf': yaw inf is not finite; expected X,Y,YAW"),
        ("1,2,-inf", r"yaw -inf is not finite"),
        ("1,2,nan", r"yaw nan is not finite"),
        ("inf,2,3", r"^--pose 'inf,2,3': x inf is not finite; expected X,Y,YAW"),
        ("1,-inf,3", r"y -inf is not finite"),
    ],
)
def test_a_non_finite_or_absurd_yaw_is_named(text, message):
    with pytest.raises(PoseError, match=message) as info:
        parse([f"--pose={text}"])
    one_line_message(info)


def test_large_but_plausible_yaws_are_poses():
    """Unwrapped headings of a long drive, and the bound itself, are accepted as given (no wrapping)."""
    poses = parse(["--pose=1,2,-720", "--pose", "1,2,7200.5", "--pose", "1,2,1e6", "--pose=1,2,-1e6"])
    np.testing.assert_array_equal(poses.poses[:, 2], [-720, 7200.5, 1e6, -1e6])


def test_pose_file(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("x,y,yaw_deg,city\n1,2,3,PIT\n")
    poses = parse(["--poses", str(path)])
    assert poses.cities == ["PIT"] and poses.poses.tolist() == [[1.0, 2.0, 3.0]]


def test_nuscenes_tokens_and_all_samples():
    tokens = fixture_tokens()
    chosen = parse(["--dataroot", str(NUSCENES_ROOT), "--token", tokens[5], "--token", tokens[0]])
    assert chosen.sample_ids == [tokens[5], tokens[0]] and chosen.cities == ["boston-seaport"] * 2
    everything = parse(["--dataroot", str(NUSCENES_ROOT), "--version", "v1.0-sdprior-fixture", "--all-samples"])
    assert everything.sample_ids == tokens
    np.testing.assert_array_equal(everything.poses[[5, 0]], chosen.poses)
    with pytest.raises(DatasetError, match="unknown sample token 'nope'"):
        parse(["--dataroot", str(NUSCENES_ROOT), "--token", "nope"])


def test_av2_timestamps_and_all_timestamps():
    everything = parse(["--av2-log", str(AV2_LOG), "--all-timestamps"])
    assert len(everything) == 2637 and everything.unique_cities() == ["PIT"]
    t = everything.sample_ids[10].rsplit("_", 1)[1]
    one = parse(["--av2-log", str(AV2_LOG), "--timestamp", t])
    np.testing.assert_array_equal(one.poses, everything.poses[[10]])
    with pytest.raises(PoseError, match="--timestamp '1.5e9': expected an integer"):
        parse(["--av2-log", str(AV2_LOG), "--timestamp", "1.5e9"])
    with pytest.raises(DatasetError, match="no pose at timestamp 5"):
        parse(["--av2-log", str(AV2_LOG), "--timestamp", "5"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--pose", "1,2,3", "--token", "abc"], "--token needs --dataroot"),
        (["--pose", "1,2,3", "--version", "v1.0-mini"], "--version needs --dataroot"),
        (["--pose", "1,2,3", "--all-samples"], "--all-samples needs --dataroot"),
        (["--pose", "1,2,3", "--timestamp", "1"], "--timestamp needs --av2-log"),
        (["--pose", "1,2,3", "--all-timestamps"], "--all-timestamps needs --av2-log"),
        (["--dataroot", str(NUSCENES_ROOT)], "--dataroot needs --token T \\(repeatable\\) or --all-samples"),
        (
            ["--dataroot", str(NUSCENES_ROOT), "--token", "a", "--all-samples"],
            "give --token T or --all-samples, not both",
        ),
        (["--av2-log", str(AV2_LOG)], "--av2-log needs --timestamp NS"),
        (["--av2-log", str(AV2_LOG), "--timestamp", "1", "--all-timestamps"], "not both"),
    ],
)
def test_misuse_is_a_one_line_sdprior_error(argv, message):
    with pytest.raises(SdpriorError, match=message) as info:
        parse(argv)
    one_line_message(info)


def test_sources_are_mutually_exclusive_and_required(capsys):
    with pytest.raises(SystemExit):
        parse(["--pose", "1,2,3", "--poses", "f.csv"])
    assert "not allowed with argument" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse([])
    assert parse([], required=False) is None
    with pytest.raises(PoseError, match="--token needs --dataroot"):
        parse(["--token", "abc"], required=False)
    # namespaces built by hand are checked too
    with pytest.raises(PoseError, match="one pose source, not several"):
        poses_from_args(argparse.Namespace(pose=["1,2,3"], poses="f.csv", dataroot=None, av2_log=None))


def test_works_in_a_sub_command_next_to_the_top_level_version_flag(capsys):
    """``sdprior <cmd> --version V`` is the nuScenes version; ``sdprior --version`` still prints sdprior's."""
    parser = argparse.ArgumentParser(prog="sdprior")
    parser.add_argument("--version", action="version", version="sdprior 0")
    sub = parser.add_subparsers(dest="command").add_parser("rasterize")
    add_pose_arguments(sub)
    args = parser.parse_args(
        ["rasterize", "--dataroot", str(NUSCENES_ROOT), "--version", "v1.0-sdprior-fixture", "--all-samples"]
    )
    assert args.nuscenes_version == "v1.0-sdprior-fixture"
    assert len(poses_from_args(args)) == 70
    with pytest.raises(SystemExit):
        parser.parse_args(["--version"])
    assert "sdprior 0" in capsys.readouterr().out
    help_text = sub.format_help()
    assert "ego poses" in help_text and "--pose=-5,3,90" in help_text
