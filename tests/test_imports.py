"""Imports: the public API is explicit, and importing sdprior stays light.

Every DataLoader worker and every DDP rank imports ``sdprior``: ``import sdprior`` and
``from sdprior import CacheDataset`` must load neither torch nor geopandas nor pandas (nor the other heavy
readers: pyarrow, pyproj, osmium, cv2...), and nothing under ``sdprior/`` imports torch at all (not even
inside a function).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

import sdprior

#: a few names the API must keep (the README's and the model's entry points); the whole list is ``sdprior.__all__``
KEY_NAMES = {"CacheDataset", "ConfigError", "EgoGrid", "Evaluator", "RasterSpec", "extract", "rasterize"}

#: top-level packages that ``import sdprior`` must not load: torch, geopandas and pandas above all, and the
#: other heavy readers and writers, which the modules import inside the functions that use them
HEAVY = ("torch", "geopandas", "pandas", "pyarrow", "pyproj", "osmium", "cv2", "tqdm", "ijson")


def _loaded_after(statement: str, tmp_path: Path) -> list[str]:
    """Heavy top-level modules in ``sys.modules`` after ``statement`` runs in a fresh interpreter."""
    probe = (
        f"{statement}\n"
        "import json, sys\n"
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize("statement", ["import sdprior", "from sdprior import CacheDataset"])
def test_import_loads_no_torch_geopandas_pandas_or_other_heavy_module(statement, tmp_path):
    assert _loaded_after(statement, tmp_path) == []


def test_public_api_is_explicit():
    """Every public name is a real attribute of the package (no ``__getattr__`` indirection), as IDEs see it."""
    public = set(sdprior.__all__)
    assert len(public) == len(sdprior.__all__), "a name is listed twice in __all__"
    assert public >= KEY_NAMES | {"__version__"}
    assert not hasattr(sdprior, "__getattr__")
    init = ast.parse((REPO / "sdprior" / "__init__.py").read_text(encoding="utf-8"))
    reexported = {
        alias.asname
        for node in init.body
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
        if alias.asname == alias.name
    }
    assert reexported == public - {"__version__"}
    for name in public - {"__version__", "CLASSES"}:
        assert getattr(sdprior, name).__module__.startswith("sdprior."), name


def test_version():
    assert sdprior.__version__ == "0.2.0"


def _torch_imports(path: Path) -> list[int]:
    """Lines of ``path`` that import torch: import statements anywhere (also inside functions),
    ``importlib.import_module("torch...")`` and ``__import__("torch...")``."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] if node.level == 0 else []
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            names = [str(node.args[0].value)] if called in {"import_module", "__import__"} else []
        else:
            continue
        if any(name.split(".")[0] == "torch" for name in names):
            lines.append(node.lineno)
    return sorted(lines)


def test_nothing_under_sdprior_imports_torch():
    files = sorted((REPO / "sdprior").rglob("*.py"))
    assert len(files) > 20
    hits = [f"{path.relative_to(REPO)}:{line}" for path in files for line in _torch_imports(path)]
    assert hits == []


def test_the_torch_import_check_finds_every_form(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import numpy\n"
        "def f():\n    import torch.nn\n"
        "def g():\n    from torch import Tensor\n"
        "import importlib\nimportlib.import_module('torch')\n"
        "__import__('torch.utils')\n"
        "from . import torch_like\n"
        "import torchvision_like\n",
        encoding="utf-8",
    )
    assert _torch_imports(probe) == [3, 5, 7, 8]
