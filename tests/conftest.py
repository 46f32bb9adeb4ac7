"""Shared test fixtures: paths of the committed fixture data, an isolated sdprior data directory, and the
scaffolding of the pmapnet tests (tiny caches, tiny run configurations, the in-process ``pmapnet`` command)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from types import SimpleNamespace

import pytest
from hypothesis import settings
from hypothesis.configuration import set_hypothesis_home_dir

# hypothesis keeps its example database and constants outside the working tree
set_hypothesis_home_dir(str(Path(tempfile.gettempdir()) / "sdprior-hypothesis"))

# deterministic property tests: the same examples on every run and machine
settings.register_profile("sdprior", derandomize=True, deadline=None, print_blob=True, database=None)
settings.load_profile("sdprior")

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "fixtures"
BOSTON_PBF = FIXTURES / "osm" / "boston-seaport.osm.pbf"
BOSTON_SHP = FIXTURES / "osm" / "boston-seaport.shp"
AV2_SD = FIXTURES / "av2_sd"
AV2_LOG = FIXTURES / "av2" / "val" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
NUSCENES_ROOT = FIXTURES / "nuscenes"
BOSTON_MAP = NUSCENES_ROOT / "maps" / "expansion" / "boston-seaport.json"

#: the keys of an alignment report (``AlignmentReport.to_dict()``, ``sdprior align --json``)
ALIGN_REPORT_KEYS = {
    "fit",
    "reference",
    "transform",
    "icp",
    "stats",
    "histogram",
    "grid",
    "settings",
    "hdmap",
    "sdmap",
    "seconds",
}


@pytest.fixture(autouse=True)
def _isolated_data_dir(tmp_path_factory, monkeypatch):
    """Default stores go to a per-session temporary directory, never to the user's home."""
    monkeypatch.setenv("SDPRIOR_DATA_DIR", str(tmp_path_factory.getbasetemp() / "sdprior-data"))


@pytest.fixture(scope="session")
def boston_store(tmp_path_factory) -> Path:
    """The default-preset Boston Seaport store, extracted once per test session."""
    from sdprior.osm.extract import extract
    from sdprior.store import write_sdmap_store

    out = tmp_path_factory.mktemp("stores") / "boston-seaport.parquet"
    write_sdmap_store(extract(city="boston-seaport", osm=BOSTON_PBF), out)
    return out


@pytest.fixture(scope="session")
def pit_store(tmp_path_factory) -> Path:
    """A Pittsburgh (PIT) store of the Argoverse 2 fixture's vector data, extracted once per test session."""
    from sdprior.osm.extract import extract
    from sdprior.store import write_sdmap_store

    out = tmp_path_factory.mktemp("stores") / "PIT.parquet"
    write_sdmap_store(extract("PIT", AV2_SD / "PIT.geojson"), out)
    return out


@pytest.fixture(scope="session")
def nuscenes_samples():
    """Every sample of the nuScenes fixture (Boston Seaport), in scene order: a PoseSet."""
    from sdprior.poses.nuscenes import NuScenesPoses

    return NuScenesPoses(NUSCENES_ROOT).pose_set()


@pytest.fixture(scope="session")
def boston_sdmap(boston_store):
    """The Boston Seaport store, loaded."""
    from sdprior.store import load_sdmap

    return load_sdmap(boston_store)


# -- shared helpers (import them with ``from conftest import ...``) ------------------------------------


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    """Run the ``sdprior`` command in-process: (exit status, stdout, stderr)."""
    from cli.sdprior import main

    status = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_one_line_error(status: int, err: str, *fragments: str, prog: str = "sdprior") -> str:
    """The promised failure form: exit 2, exactly one stderr line ``<prog>: error: ...``, no traceback,
    containing every fragment. Returns the line."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert status == 2, (status, err)
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def assert_no_leftovers(directory: Path, *names: str) -> None:
    """None of ``names`` exists in ``directory`` and no hidden temporary file (``.name...``) is left there."""
    for name in names:
        assert not (directory / name).exists(), name
    hidden = [p.name for p in directory.iterdir() if p.name.startswith(".")] if directory.exists() else []
    assert not hidden, hidden


def one_line_message(exc: pytest.ExceptionInfo) -> str:
    """An exception's message, checked to be one non-empty line."""
    message = str(exc.value)
    assert message and "\n" not in message, message
    return message


class FakeTensor:
    """Quacks like a torch tensor on an accelerator: only ``.detach().cpu().numpy()`` gives the data."""

    def __init__(self, array, device: str = "cuda:0") -> None:
        self._array, self.device, self.calls = array, device, []

    def detach(self) -> FakeTensor:
        self.calls.append("detach")
        return self

    def cpu(self) -> FakeTensor:
        self.calls.append("cpu")
        return FakeTensor(self._array, "cpu")

    def numpy(self):
        if self.device != "cpu":
            raise TypeError("can't convert cuda tensor to numpy")
        return self._array

    def __array__(self, *args, **kwargs):  # a real tensor on a GPU refuses this; so do we
        raise TypeError("use detach().cpu().numpy()")


# -- pmapnet scaffolding (torch is imported lazily: this file must load without it) ---------------------

#: the grid of the tiny pmapnet caches (``sdprior cache --range/--res``): 24 x 12 m @ 0.3 m = 40 x 80 px
TINY_RANGE, TINY_RES = "24x12", "0.3"


def _sdprior(*argv: object) -> None:
    from cli.sdprior import main

    status = main([str(a) for a in argv])
    assert status == 0, argv


def _write_poses(path: Path, poses, ids: list[str]) -> Path:
    import csv

    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["x", "y", "yaw_deg", "city", "sample_id"])
        for (x, y, yaw), sid in zip(poses, ids):
            writer.writerow([repr(float(x)), repr(float(y)), repr(float(yaw)), "PIT", sid])
    return path


def tiny_caches(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """The session's tiny pmapnet caches (built on first use with the real ``sdprior cache`` command from the
    AV2 fixture log, then reused): ``train`` (16 samples, with instances and directions), ``val`` (8),
    ``nogt`` (no HD ground truth), ``grid2`` (another grid), ``cat4`` (4 SD channels), and ``store`` (the
    PIT SD-map store). 24 x 12 m @ 0.3 m = 40 x 80 px (:data:`TINY_RANGE`, :data:`TINY_RES`).

    test_pmapnet_regression.py pins what pmapnet computes on exactly these caches: do not change them."""
    root = tmp_path_factory.getbasetemp() / "pmapnet-caches"
    names = ("lanes", "train", "val", "nogt", "grid2", "cat4")
    caches = SimpleNamespace(root=root, store=root / "PIT.parquet", **{n: root / n for n in names})
    if (root / "done").exists():
        return caches
    root.mkdir(parents=True, exist_ok=True)
    _sdprior("extract", "--city", "PIT", "--osm", AV2_SD / "PIT.geojson", "--out", caches.store)
    common = ["--sdmap", caches.store, "--hdmap", AV2_LOG, "--range", TINY_RANGE, "--res", TINY_RES]
    _sdprior("cache", "--lane-poses", 60, *common, "--out", caches.lanes)
    from sdprior.cache import CacheDataset

    lanes = CacheDataset(caches.lanes)
    ids = [f"s{i:03d}" for i in range(len(lanes))]
    train = _write_poses(root / "train.csv", lanes.poses[0:48:3], ids[0:48:3])
    val = _write_poses(root / "val.csv", lanes.poses[1:48:6], ids[1:48:6])
    _sdprior("cache", "--poses", train, *common, "--instances", "--directions", "--out", caches.train)
    _sdprior("cache", "--poses", val, *common, "--instances", "--directions", "--out", caches.val)
    _sdprior("cache", "--poses", val, "--sdmap", caches.store, "--range", TINY_RANGE, "--res", TINY_RES,
             "--out", caches.nogt)  # fmt: skip
    _sdprior("cache", "--poses", val, "--sdmap", caches.store, "--hdmap", AV2_LOG, "--range", "48x24",
             "--res", TINY_RES, "--out", caches.grid2)  # fmt: skip
    _sdprior("cache", "--poses", val, *common, "--channels", "category", "--out", caches.cat4)
    (root / "done").write_text("ok")
    return caches


@pytest.fixture(scope="module")
def caches(tmp_path_factory) -> SimpleNamespace:
    """The tiny pmapnet caches (:func:`tiny_caches`)."""
    return tiny_caches(tmp_path_factory)


@pytest.fixture
def one_thread():
    """One torch CPU thread for the test (restored after). pmapnet modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def tiny(**overrides):
    """A tiny run configuration (``RunConfig(model=TINY)``) for the 40 x 80 px caches: one CPU thread,
    batch 4, StepLR step 1000, no TensorBoard event files (tests of them turn them on); ``overrides``:
    dotted keys over it."""
    from pmapnet.config import TINY, RunConfig

    base = {"train.threads": 1, "train.batch_size": 4, "train.device": "cpu", "optim.step_size": 1000,
            "train.tensorboard": False}  # fmt: skip
    return RunConfig(model=TINY).override({**base, **overrides})


def mae_tiny(**overrides):
    """:func:`tiny` with lr 4e-3 and the tiny MAE (``[mae]`` = MAE_TINY: patch 8 on 40 x 80 px)."""
    from pmapnet.config import MAE_TINY

    return tiny(**{"optim.lr": 4e-3, **overrides}).override({"mae": MAE_TINY.to_dict()})


def quiet_train(*args, **kwargs):
    """:func:`pmapnet.engine.fit.fit` without a progress bar or epoch lines."""
    from pmapnet.engine.fit import fit

    return fit(*args, progress=False, log=lambda line: None, **kwargs)


def quiet_pretrain(*args, **kwargs):
    """:func:`quiet_train` of an MAE pre-training run (``kind="mae-pretrain"``)."""
    return quiet_train(*args, kind="mae-pretrain", **kwargs)


def run_pmapnet(capsys, *argv) -> tuple[int, str, str]:
    """Run the ``pmapnet`` command in-process: (exit status, stdout, stderr)."""
    from pmapnet.cli import main

    status = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err
