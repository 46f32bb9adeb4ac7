"""Bad inputs of ``sdprior cache`` and ``sdprior cache verify``, one table: paths, numbers, cities,
resource limits, concurrency and kill. Every case ends with exit 2, exactly one stderr line
``sdprior: error: ...``, no traceback, nothing created or changed and no hidden temporary left behind.
The concurrency and kill cases run real processes (a build running, or killed, in the same directory).
"""

from __future__ import annotations

import hashlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import AV2_LOG, AV2_SD, BOSTON_MAP, NUSCENES_ROOT, REPO, assert_one_line_error, run_cli

from sdprior.cache import verify_cache


@pytest.fixture(scope="module")
def pit_store(tmp_path_factory):
    from sdprior.osm.extract import extract
    from sdprior.store import write_sdmap_store

    pit = tmp_path_factory.mktemp("pit") / "pit.parquet"
    write_sdmap_store(extract("PIT", AV2_SD / "PIT.geojson"), pit)
    return pit


@dataclass
class Ctx:
    """What a case's argv and setup may use."""

    tmp: Path
    boston: Path
    pit: Path
    background: subprocess.Popen | None = None
    background_out: Path | None = None


@dataclass
class Case:
    id: str
    argv: Callable[[Ctx], list]
    fragments: tuple[str, ...]
    setup: Callable[[Ctx], None] | None = None
    real_process: bool = False  # run the failing command as a process of its own too


def nus(ctx: Ctx, *extra) -> list:
    """A nuScenes build into tmp/c with the Boston store."""
    return ["cache", "--sdmap", ctx.boston, "--dataroot", NUSCENES_ROOT, "--out", ctx.tmp / "c", *extra]


def write(relative: str, text: str) -> Callable[[Ctx], None]:
    def setup(ctx: Ctx) -> None:
        path = ctx.tmp / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)

    return setup


FAR_FROM_EVERYTHING = "x,y,yaw_deg\n100000,100000,0\n100100,100000,90\n"
BOSTON_OUTSIDE_HD = "x,y,yaw_deg,city\n2500,2000,0,boston-seaport\n2600,2100,0,boston-seaport\n"
PIT_POSES = "x,y,yaw_deg,city\n1400,100,0,PIT\n"

#: a build slow enough to be caught running (70 chunks of 1 sample with every target)
SLOW = ("--hdmap", "auto", "--instances", "--directions", "--chunk-size", "1", "--res", "0.15")


def cli_process(*argv) -> list[str]:
    return [sys.executable, "-m", "cli.sdprior", *[str(a) for a in argv]]


def start_background(ctx: Ctx, wait_records: int) -> None:
    """A real ``sdprior cache`` process building tmp/c (seed 0), once it has finished ``wait_records`` chunks."""
    out = ctx.tmp / "c"
    ctx.background_out = out
    ctx.background = subprocess.Popen(
        cli_process(*nus(ctx, *SLOW)), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list((out / "chunks").glob("*.json"))) < wait_records:
        if ctx.background.poll() is not None:
            break
        time.sleep(0.01)


def running_build(ctx: Ctx) -> None:
    start_background(ctx, 1)


def killed_build(ctx: Ctx) -> None:
    """A build killed (SIGKILL) after 3 chunks, plus the temporaries a kill in mid-write leaves."""
    start_background(ctx, 3)
    assert ctx.background is not None
    ctx.background.send_signal(signal.SIGKILL)
    ctx.background.wait()
    ctx.background = None
    ctx.background_out = None  # it is dead: its directory must stay exactly as it was
    out = ctx.tmp / "c"
    assert (out / ".lock").exists()  # what the kill left
    (out / "chunks" / ".sd-00060.npy.k1ll3d.tmp").write_bytes(b"half")
    (out / ".manifest.json.k1ll3d.tmp").write_text("{")


def built_cache(ctx: Ctx) -> None:
    status = subprocess.run(cli_process(*nus(ctx, "--chunk-size", "32")), cwd=REPO, capture_output=True)
    assert status.returncode == 0, status.stderr


CASES = [
    # -- paths ---------------------------------------------------------------------------------------------
    Case("out-is-a-file", lambda c: nus(c)[:-1] + [c.tmp / "c.npy"], ("c.npy is a file",), write("c.npy", "x")),
    Case("out-holds-other-files", nus, ("exists and is not an sdprior cache",), write("c/notes.txt", "mine")),
    Case(
        "out-is-the-dataroot",
        lambda c: nus(c)[:-1] + [NUSCENES_ROOT],
        ("nuscenes exists and is not an sdprior cache",),
    ),
    Case("no-out", lambda c: nus(c)[:-2], ("give --out CACHE_DIR",)),
    Case(
        "store-missing",
        lambda c: ["cache", "--sdmap", c.tmp / "none.parquet", "--dataroot", NUSCENES_ROOT, "--out", c.tmp / "c"],
        ("SD-map store not found",),
    ),
    Case(
        "dataroot-missing",
        lambda c: ["cache", "--sdmap", c.boston, "--dataroot", c.tmp / "nowhere", "--out", c.tmp / "c"],
        ("dataroot not found",),
    ),
    Case(
        "pose-file-missing",
        lambda c: ["cache", "--sdmap", c.boston, "--poses", c.tmp / "none.csv", "--out", c.tmp / "c"],
        ("pose file not found",),
    ),
    Case("hdmap-missing", lambda c: nus(c, "--hdmap", c.tmp / "none.json"), ("HD map not found",)),
    Case(
        "av2-root-missing",
        lambda c: ["cache", "--sdmap", c.pit, "--av2-root", c.tmp / "nowhere", "--out", c.tmp / "c"],
        ("not found",),
    ),
    Case("no-samples", lambda c: ["cache", "--sdmap", c.boston, "--out", c.tmp / "c"], ("no samples",)),
    Case(
        "lane-poses-without-hdmap",
        lambda c: ["cache", "--sdmap", c.pit, "--lane-poses", "10", "--out", c.tmp / "c"],
        ("--lane-poses needs --hdmap",),
    ),
    Case(
        "hdmap-auto-with-a-pose-file",
        lambda c: ["cache", "--sdmap", c.boston, "--poses", c.tmp / "p.csv", "--hdmap", "auto", "--out", c.tmp / "c"],
        ("'auto'", "pose file"),
        write("p.csv", BOSTON_OUTSIDE_HD),
    ),
    Case("targets-without-hdmap", lambda c: nus(c, "--directions"), ("instance and direction targets", "HD map")),
    Case("two-sample-sources", lambda c: nus(c, "--poses", c.tmp / "p.csv"), ("not allowed with",)),
    Case("unknown-action", lambda c: ["cache", "verfy", c.tmp / "c"], ("invalid choice: 'verfy'",)),
    Case("repair-without-verify", lambda c: nus(c, "--repair"), ("--repair goes with 'sdprior cache verify",)),
    Case("verify-without-dir", lambda c: ["cache", "verify"], ("usage: sdprior cache verify CACHE_DIR",)),
    Case("verify-missing-dir", lambda c: ["cache", "verify", c.tmp / "nowhere"], ("does not exist",)),
    Case("verify-a-file", lambda c: ["cache", "verify", c.tmp / "f.npy"], ("is a file",), write("f.npy", "x")),
    Case(
        "verify-not-a-cache",
        lambda c: ["cache", "verify", c.tmp / "d"],
        ("not an sdprior cache (no manifest.json)",),
        write("d/notes.txt", "x"),
    ),
    Case(
        "verify-unreadable-manifest",
        lambda c: ["cache", "verify", c.tmp / "d"],
        ("unreadable manifest",),
        write("d/manifest.json", "{"),
    ),
    Case(
        "verify-foreign-manifest",
        lambda c: ["cache", "verify", c.tmp / "d"],
        ("not a cache manifest",),
        write("d/manifest.json", '{"format": "something-else"}'),
    ),
    Case(
        "verify-with-build-options",
        lambda c: ["cache", "verify", c.tmp / "d", "--out", c.tmp / "e"],
        ("'cache verify' takes CACHE_DIR", "--out"),
    ),
    # -- nuScenes scene selections (--split, --scenes) ----------------------------------------------------
    Case(
        "split-unknown",
        lambda c: nus(c, "--split", "vall"),
        ("unknown nuScenes split 'vall'", "known: train, val, test, mini_train, mini_val", "--scenes"),
    ),
    Case(
        "split-none-of-its-scenes-in-the-dataroot",  # the fixture's scene names are not official ones
        lambda c: nus(c, "--split", "mini_val", "--hdmap", "auto"),
        ("none of the 2 scenes of split 'mini_val' is in", "v1.0-sdprior-fixture, 2 scenes: scene-sdprior-0001"),
    ),
    Case("split-and-scenes", lambda c: nus(c, "--split", "val", "--scenes", c.tmp / "s.txt"), ("not allowed with",)),
    Case(
        "split-without-dataroot",
        lambda c: ["cache", "--sdmap", c.boston, "--split", "val", "--out", c.tmp / "c"],
        ("split 'val' selects scenes of a nuScenes --dataroot: give --dataroot",),
    ),
    Case(
        "split-with-av2-logs",
        lambda c: ["cache", "--sdmap", c.pit, "--av2-root", AV2_LOG.parent, "--split", "val", "--out", c.tmp / "c"],
        ("split 'val'", "not Argoverse 2 logs", "give it as --av2-root"),
    ),
    Case(
        "scenes-with-av2-logs",
        lambda c: ["cache", "--sdmap", c.pit, "--av2-root", AV2_LOG, "--scenes", c.tmp / "s.txt", "--out", c.tmp / "c"],
        ("s.txt selects scenes of a nuScenes --dataroot, not Argoverse 2 logs",),
        write("s.txt", "scene-0103\n"),
    ),
    Case(
        "split-with-a-pose-file",
        lambda c: ["cache", "--sdmap", c.boston, "--poses", c.tmp / "p.csv", "--split", "val", "--out", c.tmp / "c"],
        ("split 'val'", "--poses is a sample source of its own"),
        write("p.csv", BOSTON_OUTSIDE_HD),
    ),
    Case(
        "split-with-lane-poses",
        lambda c: [
            "cache",
            "--sdmap",
            c.pit,
            "--lane-poses",
            "10",
            "--hdmap",
            AV2_LOG,
            "--split",
            "val",
            "--out",
            c.tmp / "c",
        ],
        ("split 'val'", "--lane-poses is a sample source of its own"),
    ),
    Case("scenes-file-missing", lambda c: nus(c, "--scenes", c.tmp / "none.txt"), ("scene list not found",)),
    Case(
        "scenes-file-unknown-scenes",
        lambda c: nus(c, "--scenes", c.tmp / "s.txt"),
        (
            "s.txt: 2 of its 3 scenes are not in",
            "scene-0061 (line 3), scene-sdprior-0003 (line 4)",
            "1 is a nuScenes train scene (v1.0-trainval)",
        ),
        write("s.txt", "# geo split\nscene-sdprior-0001\nscene-0061\nscene-sdprior-0003\n"),
    ),
    Case(
        "scenes-file-names-no-scene",
        lambda c: nus(c, "--scenes", c.tmp / "s.txt"),
        ("s.txt names no scene",),
        write("s.txt", "# nothing yet\n\n"),
    ),
    Case(
        "scenes-file-several-words-a-line",
        lambda c: nus(c, "--scenes", c.tmp / "s.txt"),
        ("s.txt:1:", "holds several words", "one scene name or token a line"),
        write("s.txt", "scene-sdprior-0001, scene-sdprior-0002\n"),
    ),
    Case(
        "scenes-file-not-text",
        lambda c: nus(c, "--scenes", c.tmp / "s.txt"),
        ("s.txt is not a UTF-8 text file",),
        lambda c: (c.tmp / "s.txt").write_bytes(b"\xff\xfe\x00scene"),
    ),
    Case("scenes-file-is-a-directory", lambda c: nus(c, "--scenes", c.tmp), ("is a directory",)),
    Case(
        "verify-with-split",
        lambda c: ["cache", "verify", c.tmp / "d", "--split", "val"],
        ("'cache verify' takes CACHE_DIR", "--split"),
    ),
    # -- numbers -----------------------------------------------------------------------------------------
    Case("shard-i-not-below-n", lambda c: nus(c, "--shard", "3/2"), ("--shard must be i/n", "3/2")),
    Case("shard-not-a-fraction", lambda c: nus(c, "--shard", "x"), ("--shard must be i/n", "'x'")),
    Case("shard-of-zero", lambda c: nus(c, "--shard", "0/0"), ("--shard must be i/n", "0/0")),
    Case("shard-negative", lambda c: nus(c, "--shard=-1/2"), ("--shard must be i/n", "-1/2")),
    Case("chunk-size-zero", lambda c: nus(c, "--chunk-size", "0"), ("--chunk-size must be a positive integer",)),
    Case("chunk-size-not-a-number", lambda c: nus(c, "--chunk-size", "many"), ("--chunk-size", "'many'")),
    Case("workers-zero", lambda c: nus(c, "--workers", "0"), ("--workers must be a positive integer",)),
    Case("workers-negative", lambda c: nus(c, "--workers=-2"), ("--workers must be a positive integer",)),
    Case(
        "stride-zero",
        lambda c: ["cache", "--sdmap", c.pit, "--av2-root", AV2_LOG, "--stride", "0", "--out", c.tmp / "c"],
        ("--stride must be a positive integer",),
    ),
    *[
        Case(
            f"lane-poses-{name}",
            lambda c, v=value: [
                "cache",
                "--sdmap",
                c.pit,
                f"--lane-poses={v}",
                "--hdmap",
                AV2_LOG,
                "--out",
                c.tmp / "c",
            ],
            ("--lane-poses must be a positive number",),
        )
        for name, value in (("zero", "0"), ("negative", "-5"), ("nan", "nan"), ("inf", "inf"))
    ],
    Case("res-zero", lambda c: nus(c, "--res", "0"), ("--res",)),
    Case("res-nan", lambda c: nus(c, "--res", "nan"), ("--res",)),
    Case("range-zero", lambda c: nus(c, "--range", "0x30"), ("--range",)),
    Case("thickness-zero", lambda c: nus(c, "--thickness", "0"), ("--thickness must be a positive integer",)),
    Case("noise-negative", lambda c: nus(c, "--noise-xy=-1"), ("--noise-xy",)),
    Case("seed-negative", lambda c: nus(c, "--seed=-2"), ("--seed",)),
    Case("seed-fraction", lambda c: nus(c, "--seed", "1.5"), ("--seed", "'1.5'")),
    # -- resource limits -------------------------------------------------------------------------------
    Case("max-samples-zero", lambda c: nus(c, "--max-samples", "0"), ("must be a positive integer",)),
    Case("over-max-samples", lambda c: nus(c, "--max-samples", "10"), ("plans 70 samples", "samples 10")),
    Case(
        "lane-poses-plan-millions",
        lambda c: ["cache", "--sdmap", c.pit, "--lane-poses", "0.001", "--hdmap", AV2_LOG, "--out", c.tmp / "c"],
        ("--lane-poses 0.001", "plans 4,0", "samples 1,000,000"),
    ),
    Case(
        "over-max-disk",
        lambda c: nus(c, "--hdmap", "auto", "--max-disk-gb", "0.001"),
        ("needs about 23.5 MB of disk", "70 samples x 320.0 kB", "gb 0.001"),
    ),
    Case("max-disk-nan", lambda c: nus(c, "--max-disk-gb", "nan"), ("must be a positive number",)),
    Case(
        "over-max-memory",
        lambda c: nus(c, "--chunk-size", "64", "--workers", "2", "--max-memory-gb", "0.01"),
        ("needs about", "of memory", "2 processes x chunks of 64 samples x 80.0 kB", "--chunk-size"),
    ),
    # -- cities and coverage ---------------------------------------------------------------------------
    Case(
        "hdmap-of-another-city",
        lambda c: ["cache", "--city", "boston", "--dataroot", NUSCENES_ROOT, "--hdmap", AV2_LOG, "--out", c.tmp / "c"],
        ("samples are in 'boston-seaport'", "is of 'PIT'"),
    ),
    Case(
        "store-of-another-city",
        lambda c: ["cache", "--sdmap", c.pit, "--dataroot", NUSCENES_ROOT, "--out", c.tmp / "c"],
        ("boston-seaport", "PIT"),
    ),
    Case(
        "poses-far-from-the-store",
        lambda c: ["cache", "--sdmap", c.boston, "--poses", c.tmp / "p.csv", "--out", c.tmp / "c"],
        ("SD-map store", "does not cover any of its 2 samples", "x 100000..100100"),
        write("p.csv", FAR_FROM_EVERYTHING),
    ),
    Case(
        "poses-far-from-the-hdmap",
        lambda c: [
            "cache",
            "--sdmap",
            c.boston,
            "--poses",
            c.tmp / "p.csv",
            "--hdmap",
            BOSTON_MAP,
            "--out",
            c.tmp / "c",
        ],
        ("the HD map", "boston-seaport.json", "does not cover any of its 2 samples"),
        write("p.csv", BOSTON_OUTSIDE_HD),
    ),
    Case(
        "poses-of-another-city-than-the-hdmap",
        lambda c: ["cache", "--sdmap", c.pit, "--poses", c.tmp / "p.csv", "--hdmap", BOSTON_MAP, "--out", c.tmp / "c"],
        ("samples are in 'PIT'", "is of 'boston-seaport'"),
        write("p.csv", PIT_POSES),
    ),
    Case(
        "unknown-city",
        lambda c: ["cache", "--city", "atlantis", "--dataroot", NUSCENES_ROOT, "--out", c.tmp / "c"],
        ("unknown city 'atlantis'",),
    ),
    # -- one configuration per cache: concurrency and kill ----------------------------------------------
    Case(
        "another-config-into-an-existing-cache",
        lambda c: nus(c, "--chunk-size", "16"),
        ("holds a cache of another configuration", "config.chunk_size"),
        built_cache,
    ),
    Case(
        "another-config-while-a-build-runs",
        lambda c: nus(c, *SLOW, "--seed", "1"),
        ("holds a cache of another configuration", "config.noise.seed"),
        running_build,
        real_process=True,
    ),
    Case(
        "another-config-after-a-killed-build",
        lambda c: nus(c, *SLOW, "--noise-xy", "0.5"),
        ("holds a cache of another configuration", "config.noise.xy_m"),
        killed_build,
        real_process=True,
    ),
]


def _snapshot(root: Path, skip: Path | None) -> dict[str, str]:
    """Every visible file under ``root`` (but ``skip``) -> sha256 of its bytes."""
    found = {}
    for path in sorted(root.rglob("*")):
        if skip is not None and (path == skip or skip in path.parents):
            continue
        if any(part.startswith(".") for part in path.relative_to(root).parts):
            continue
        found[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "dir"
    return found


def _hidden(root: Path, skip: Path | None) -> list[str]:
    return [
        str(p.relative_to(root))
        for p in root.rglob(".*")
        if not (skip is not None and (p == skip or skip in p.parents))
    ]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_leaves_nothing(case, tmp_path, boston_store, pit_store, capsys):
    ctx = Ctx(tmp_path, boston_store, pit_store)
    if case.setup is not None:
        case.setup(ctx)
    before = _snapshot(tmp_path, ctx.background_out)
    argv = [str(a) for a in case.argv(ctx)]
    try:
        if case.real_process:
            done = subprocess.run(cli_process(*argv), cwd=REPO, capture_output=True, text=True, timeout=120)
            status, err = done.returncode, done.stderr
        else:
            status, _, err = run_cli(capsys, *argv)
        assert_one_line_error(status, err, *case.fragments)
        assert _snapshot(tmp_path, ctx.background_out) == before  # nothing created, changed or removed
        assert not _hidden(tmp_path, ctx.background_out), _hidden(tmp_path, ctx.background_out)
    finally:
        if ctx.background is not None:
            _, errors = ctx.background.communicate(timeout=120)
            assert ctx.background.returncode == 0, errors
    if ctx.background_out is not None:  # the build that was running is whole, of its own configuration
        report = verify_cache(ctx.background_out, progress=False)
        assert report["ok"] == report["chunks"] == 70 and not report["problems"]
        assert not _hidden(ctx.background_out, None)


def test_the_table_covers_every_kind_of_bad_input():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)) >= 50
    for kind in ("out-", "verify-", "shard-", "lane-poses-", "max-", "city", "while-a-build-runs", "killed"):
        assert any(kind in i for i in ids), kind
