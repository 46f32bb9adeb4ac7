"""The ``sdprior`` command: discovers sub-commands in :mod:`cli.commands` and runs one.

User errors (:class:`sdprior.errors.SdpriorError`, missing files, interrupted jobs) end with a one-line
``sdprior: error: ...`` message and exit status 2 (130 when interrupted), never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import sys
import warnings
from collections.abc import Sequence

from sdprior import __version__
from sdprior.errors import ConfigError, SdpriorError, first_line

from . import commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sdprior",
        description="Turn OpenStreetMap into SD-map priors for online HD-map generation.",
    )
    parser.add_argument("--version", action="version", version=f"sdprior {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        commands.add_command(subparsers, importlib.import_module(f"{commands.__name__}.{info.name}"))
    return parser


#: library parameter names -> the flags that set them, so a ConfigError names what the user typed
PARAMETER_FLAGS = {
    "range_m": "--range",
    "resolution": "--res",
    "thickness_px": "--thickness",
    "thickness_m": "--thickness-m",
    "channels": "--channels",
    "noise_xy_m": "--noise-xy",
    "noise_yaw_deg": "--noise-yaw",
    "seed": "--seed",
    "max_distance_m": "--max-distance",
    "chunk_size": "--chunk-size",
    "workers": "--workers",
    "stride": "--stride",
    "bands_m": "--bands",
    "thresholds_m": "--thresholds",
    "threshold": "--threshold",
    "step_m": "--step",
    "interpolation": "--interp",
    "batch_size": "--batch",
    "spacing_m": "--spacing",
    "lane_spacing_m": "--lane-poses",
    "margin_m": "--margin",
    "trim": "--trim",
    "huber_m": "--huber",
    "reach_m": "--reach",
    "shard": "--shard",
    "include": "--include",
    "hdmap": "--hdmap",
    "dataroot": "--dataroot",
    "av2_root": "--av2-root",
    "pose_file": "--poses",
    "exclude": "--exclude",
}

_PARAMETER = re.compile(r"(?<![-\w])(" + "|".join(sorted(PARAMETER_FLAGS, key=len, reverse=True)) + r")\b")


def flag_message(message: str) -> str:
    """A library message with its parameter names replaced by the command's flags (``range_m`` -> ``--range``)."""
    return _PARAMETER.sub(lambda m: PARAMETER_FLAGS[m.group(1)], message)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (far poses, skipped ways...) as one line each, like errors."""
    print(f"sdprior: warning: {message}", file=file or sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    warnings.showwarning = _show_warning
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"sdprior: error: {flag_message(first_line(exc))}", file=sys.stderr)
        return 2
    except SdpriorError as exc:
        print(f"sdprior: error: {first_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sdprior: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except MemoryError:
        print(
            "sdprior: error: not enough memory for this job; use fewer poses per call, a smaller --range "
            "or a coarser --res (or build a cache, which works in chunks)",
            file=sys.stderr,
        )
        return 2
    except (FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        print(f"sdprior: error: {exc.strerror or exc}: {exc.filename}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
