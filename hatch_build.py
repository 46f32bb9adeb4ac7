"""Build hook: the `sdprior_cli` package of an editable install.

A wheel installs the repository's ``cli/`` folder as ``sdprior_cli`` (``[tool.hatch.build.targets.wheel.force-include]``
in pyproject.toml), so it claims no generic ``cli`` name in site-packages. An editable install is exact
(``dev-mode-exact``: an import hook maps ``sdprior`` and ``pmapnet`` onto the work tree, the repository root is
not put on ``sys.path``) and cannot rename a folder, so this hook adds one file to the editable wheel:
``sdprior_cli/__init__.py``, whose ``__path__`` is the work tree's ``cli/``. ``sdprior_cli.sdprior:main`` (the
console script) then runs the work tree's code in both install modes, and ``import cli`` fails in both.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from hatchling.builders.hooks.plugin.interface import BuildHookInterface

SHIM = '''"""Editable install of sdprior: this package is the work tree's cli/ folder ({cli})."""

__path__ = [{cli!r}]
'''


class CustomBuildHook(BuildHookInterface):
    """Adds ``sdprior_cli/__init__.py`` to editable wheels; standard wheels are left as configured."""

    def initialize(self, version: str, build_data: dict[str, Any]) -> None:
        if self.target_name != "wheel" or version != "editable":
            return
        self._shim_dir = tempfile.mkdtemp(prefix="sdprior-build-")
        shim = Path(self._shim_dir) / "__init__.py"
        shim.write_text(SHIM.format(cli=str(Path(self.root).resolve() / "cli")), encoding="utf-8")
        build_data["force_include_editable"][str(shim)] = "sdprior_cli/__init__.py"

    def finalize(self, version: str, build_data: dict[str, Any], artifact_path: str) -> None:
        shim_dir = getattr(self, "_shim_dir", None)
        if shim_dir is not None:
            shutil.rmtree(shim_dir, ignore_errors=True)
