"""Packaging: what the wheel installs, the console scripts, the one version, and the install command.

The wheel is built in-process with the project's build backend (hatchling, from the ``test`` extra), which
takes well under a second; the slowest test (1-2 s) runs the CLI from the unpacked wheel.
"""

from __future__ import annotations

import ast
import configparser
import email
import importlib.metadata
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from conftest import REPO

import sdprior

wheel_builder = pytest.importorskip(
    "hatchling.builders.wheel", reason="hatchling (the build backend, in the `test` extra) is not installed"
)

DIST_INFO = f"sdprior-{sdprior.__version__}.dist-info"


def _build(directory: Path, version: str) -> Path:
    builder = wheel_builder.WheelBuilder(str(REPO))
    (artifact,) = builder.build(directory=str(directory), versions=[version])
    return Path(artifact)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return _build(tmp_path_factory.mktemp("wheel"), "standard")


@pytest.fixture(scope="module")
def wheel_names(wheel) -> list[str]:
    with zipfile.ZipFile(wheel) as zf:
        return zf.namelist()


def _read(wheel: Path, name: str) -> str:
    with zipfile.ZipFile(wheel) as zf:
        return zf.read(name).decode()


def _entry_points(text: str) -> dict[str, str]:
    parser = configparser.ConfigParser()
    parser.read_string(text)
    return dict(parser["console_scripts"])


def test_wheel_installs_no_top_level_cli(wheel_names):
    top = {name.split("/")[0] for name in wheel_names}
    assert top == {"sdprior", "sdprior_cli", "pmapnet", DIST_INFO}
    assert not any(name.startswith("cli/") for name in wheel_names)


def test_wheel_carries_every_cli_module_as_sdprior_cli(wheel_names):
    cli_files = sorted(p.relative_to(REPO / "cli").as_posix() for p in (REPO / "cli").rglob("*.py"))
    assert "sdprior.py" in cli_files and "commands/__init__.py" in cli_files
    shipped = sorted(n.removeprefix("sdprior_cli/") for n in wheel_names if n.startswith("sdprior_cli/"))
    assert shipped == cli_files


def test_wheel_carries_the_embedded_osm_data_and_no_repository_files(wheel_names):
    assert "sdprior/_data/boston-seaport.osm.pbf" in wheel_names
    assert "sdprior/_data/PROVENANCE.md" in wheel_names
    assert "sdprior/_data/nuscenes_splits.json" in wheel_names  # the nuScenes devkit's split lists
    assert "sdprior/_data/make_nuscenes_splits.py" not in wheel_names  # the maintainer script that makes them
    assert not [n for n in wheel_names if n.split("/")[0] in {"tests", "fixtures", "benchmarks", "hatch_build.py"}]


def test_console_scripts_point_at_shipped_modules(wheel, wheel_names):
    scripts = _entry_points(_read(wheel, f"{DIST_INFO}/entry_points.txt"))
    assert scripts == {"sdprior": "sdprior_cli.sdprior:main", "pmapnet": "pmapnet.cli:main"}
    for target in scripts.values():
        module = target.split(":")[0].replace(".", "/")
        assert f"{module}.py" in wheel_names or f"{module}/__init__.py" in wheel_names, target


def test_one_version_and_torch_only_in_the_model_extra(wheel):
    metadata = email.message_from_string(_read(wheel, f"{DIST_INFO}/METADATA"))
    assert metadata["Version"] == sdprior.__version__ == "0.2.0"
    requires = metadata.get_all("Requires-Dist")
    torch = [r for r in requires if re.match(r"torch\b", r)]
    assert torch and all("extra == 'model'" in r for r in torch), torch
    test_extra = {re.match(r"[\w-]+", r).group(0) for r in requires if "extra == 'test'" in r}
    assert {"pytest", "hypothesis", "ruff", "mypy", "hatchling"} <= test_extra


@pytest.fixture(scope="module")
def editable(tmp_path_factory) -> Path:
    pytest.importorskip(
        "editables", reason="editables (hatchling's exact editable installs, `test` extra) is not installed"
    )
    return _build(tmp_path_factory.mktemp("editable"), "editable")


def test_editable_wheel_maps_exactly_the_distributions_packages(editable):
    """``dev-mode-exact``: no ``.pth`` puts a directory (the repository root) on ``sys.path``; an import hook maps
    ``sdprior`` and ``pmapnet`` onto the work tree and ``sdprior_cli`` is a package whose __path__ is cli/."""
    names = zipfile.ZipFile(editable).namelist()
    assert not any(n.startswith("cli/") for n in names)
    pth = [n for n in names if n.endswith(".pth")]
    assert pth == ["_editable_impl_sdprior.pth"], pth
    assert all(line.startswith("import ") for line in _read(editable, pth[0]).splitlines() if line.strip())
    hook = _read(editable, "_editable_impl_sdprior.py")
    mapped = dict(re.findall(r"map_module\('(\w+)', '([^']+)'\)", hook))
    assert mapped == {name: str((REPO / name / "__init__.py").resolve()) for name in ("sdprior", "pmapnet")}
    namespace: dict = {}
    exec(_read(editable, "sdprior_cli/__init__.py"), namespace)
    assert namespace["__path__"] == [str((REPO / "cli").resolve())]
    metadata = email.message_from_string(_read(editable, f"{DIST_INFO}/METADATA"))
    assert any(re.match(r"editables\b", r) for r in metadata.get_all("Requires-Dist")), "the import hook's runtime"
    assert _entry_points(_read(editable, f"{DIST_INFO}/entry_points.txt"))["sdprior"] == "sdprior_cli.sdprior:main"


_PROBE = """
import importlib.util, site, sys
sys.path.append(sys.argv[2])  # this interpreter's packages (numpy, editables, ...), without running their .pth
site.addsitedir(sys.argv[1])  # the unpacked editable wheel: its .pth runs as at install
sys.path.insert(0, sys.path.pop(sys.path.index(sys.argv[1])))  # ... and it comes first
import sdprior, pmapnet, sdprior_cli.sdprior
print(sdprior.__file__, pmapnet.__file__, sdprior_cli.__file__, sdprior_cli.sdprior.__file__)
print(importlib.util.find_spec("cli"), importlib.util.find_spec("hatch_build"), importlib.util.find_spec("tests"))
"""


def test_editable_install_imports_the_work_tree_but_not_cli(editable, tmp_path):
    """From another directory, the unpacked editable wheel imports sdprior, pmapnet and sdprior_cli from the work
    tree, and not ``cli`` (nor any other top-level name of the repository)."""
    site_dir = tmp_path / "site"
    zipfile.ZipFile(editable).extractall(site_dir)
    packages = Path(wheel_builder.__file__).resolve().parents[2]  # where hatchling (and the rest) is installed
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run(
        [sys.executable, "-S", "-c", _PROBE, str(site_dir), str(packages)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    files, specs = done.stdout.splitlines()
    assert files.split() == [
        str(REPO / "sdprior" / "__init__.py"),
        str(REPO / "pmapnet" / "__init__.py"),
        str(site_dir / "sdprior_cli" / "__init__.py"),
        str(REPO / "cli" / "sdprior.py"),
    ]
    assert specs == "None None None"


def test_the_installed_project_claims_no_cli_import_name(tmp_path):
    """Whichever way this interpreter has the project (editable or wheel), ``import cli`` works only under pytest's
    ``pythonpath``, never from another directory."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    probe = "import importlib.util as u; print(u.find_spec('cli') is None, u.find_spec('sdprior_cli') is not None)"
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    )
    no_cli, has_sdprior_cli = done.stdout.split()
    assert no_cli == "True", "`import cli` resolves outside the repository: reinstall with README's first command"
    try:
        importlib.metadata.distribution("sdprior")
    except importlib.metadata.PackageNotFoundError:
        return
    assert has_sdprior_cli == "True"


def test_unpacked_wheel_runs_the_main_job_from_another_directory(wheel, tmp_path):
    """The installed layout (no repository on the path first) extracts Boston from the embedded data."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "SDPRIOR_DATA_DIR": str(tmp_path / "data")}
    probe = "import sdprior, sdprior_cli; print(sdprior.__file__); print(sdprior_cli.__file__)"
    files = subprocess.run([sys.executable, "-c", probe], cwd=work, env=env, capture_output=True, text=True, check=True)
    assert all(Path(line).is_relative_to(site) for line in files.stdout.split()), files.stdout
    splits = "from sdprior.poses.nuscenes_splits import split_scenes as s; print(len(s('train')), len(s('val')))"
    counts = subprocess.run([sys.executable, "-c", splits], cwd=work, env=env, capture_output=True, text=True)
    assert counts.returncode == 0 and counts.stdout.split() == ["700", "150"], counts.stderr  # read from the wheel
    done = subprocess.run(
        [sys.executable, "-m", "sdprior_cli.sdprior", "extract", "--city", "boston-seaport", "--out", "boston.parquet"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "boston-seaport: 372 ways" in done.stdout
    assert (work / "boston.parquet").is_file()


def _absolute_cli_imports(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [f"{path.name}:{node.lineno}" for alias in node.names if alias.name.split(".")[0] == "cli"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "cli":
            found.append(f"{path.name}:{node.lineno}")
    return found


def test_cli_modules_import_each_other_relatively():
    """``cli/`` is installed as ``sdprior_cli``: an absolute ``cli.`` import would break the installed command."""
    found = [hit for path in sorted((REPO / "cli").rglob("*.py")) for hit in _absolute_cli_imports(path)]
    assert found == []


def _install_args(command: str) -> list[str]:
    match = re.search(r"\.venv/bin/pip install (.*?)(?:&&|\|\||$)", command, flags=re.M)
    assert match, command
    return [a for a in match.group(1).split() if not a.startswith(("--quiet", "--disable-pip-version-check"))]


def test_readme_and_ci_install_the_same_way_with_the_torch_pin():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    first_command = readme.split("```bash\n", 1)[1].splitlines()[0]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert _install_args(first_command) == _install_args(ci) == ["-c", "constraints.txt", "-e", '".[test,model]"']
    pins = (REPO / "constraints.txt").read_text(encoding="utf-8").splitlines()
    assert "torch==2.13.0" in pins
