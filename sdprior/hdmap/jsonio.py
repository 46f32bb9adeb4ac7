"""Reading HD-map JSON files with one-line :class:`~sdprior.errors.HDMapError` messages."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import HDMapError


def load_json_object(path: str | Path) -> dict[str, Any]:
    """Parse a JSON file whose top level must be an object; every failure is an :class:`HDMapError`."""
    path = Path(path)
    if not path.is_file():
        raise HDMapError(f"HD map not found: {path}")
    try:
        with open(path, "rb") as fh:
            data = json.load(fh)
    except json.JSONDecodeError as exc:
        raise HDMapError(f"{path.name}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError:
        raise HDMapError(f"{path.name}: not valid JSON (not UTF-8 text)") from None
    except OSError as exc:
        raise HDMapError(f"cannot read HD map {path}: {exc.strerror or exc}") from None
    if not isinstance(data, dict):
        raise HDMapError(
            f"{path.name}: not an HD map (expected a JSON object of map layers, got {type(data).__name__})"
        )
    return data
