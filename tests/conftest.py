"""Shared test fixtures: paths of the committed fixture data, an isolated sdprior data directory."""

from __future__ import annotations

import tempfile
from pathlib import Path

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
