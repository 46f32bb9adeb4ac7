"""The ``sdprior`` command: discovers sub-commands in :mod:`cli.commands` and runs one.

Every user error ends with a one-line ``sdprior: error: ...`` message and exit status 2 (130 when
interrupted), never a traceback and never argparse's usage block: argument errors (:class:`Parser`),
:class:`sdprior.errors.SdpriorError` (a :class:`~sdprior.errors.ConfigError` names the library
parameter; :data:`PARAMETER_FLAGS` turns it into the flag), missing files, lack of memory.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import pkgutil
import re
import sys
import warnings
from collections.abc import Mapping, Sequence
from functools import cache
from typing import Any, NoReturn

from sdprior import __version__
from sdprior.errors import ConfigError, SdpriorError, first_line

from . import commands


class Parser(argparse.ArgumentParser):
    """An :class:`argparse.ArgumentParser` whose errors are one line: :meth:`error` raises a
    :class:`~sdprior.errors.ConfigError` that :func:`main` prints as ``sdprior: error: ...`` (exit 2).

    The message gets a hint where argparse's is not enough: a value starting with ``-`` read as an
    option (``--pose -5,3,90``: write ``--pose=-5,3,90``), the closest choice or flag to a mistyped
    one, and the ``--help`` that shows the usage. ``--help`` itself is argparse's.
    """

    _argv: list[str]

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        self._argv = [str(a) for a in (sys.argv[1:] if args is None else args)]
        return super().parse_known_args(args, namespace)

    def parse_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> argparse.Namespace:
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            command = self.sub_parsers().get(str(getattr(parsed, "command", None)))
            (command or self).error(unrecognized_message(extras, command or self))
        return parsed

    def sub_parsers(self) -> Mapping[str, Parser]:
        """The sub-command parsers by name (none for a sub-command's own parser)."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                return action.choices
        return {}

    def error(self, message: str) -> NoReturn:
        raise ConfigError(f"{explain(message, getattr(self, '_argv', []))} (see '{self.prog} --help')")


def explain(message: str, argv: Sequence[str]) -> str:
    """argparse's ``message`` with a hint: the ``=`` form for a value argparse read as an option, the
    closest valid choice."""
    missing = re.fullmatch(r"argument (?P<flags>[^:]+): expected one argument", message)
    if missing:
        flags = missing["flags"].split("/")
        for token, value in zip(argv, argv[1:]):
            if token.startswith("--") and any(f.startswith(token) for f in flags) and value.startswith("-"):
                return f"{message} ({value!r} starts with '-' and is read as an option: write {token}={value})"
        return message
    choice = re.search(r"invalid choice: '(?P<value>[^']*)' \(choose from (?P<choices>.*)\)$", message)
    if choice:
        close = difflib.get_close_matches(choice["value"], re.findall(r"'([^']*)'", choice["choices"]), n=1)
        if close:
            return f"{message}: did you mean {close[0]!r}?"
    return message


def unrecognized_message(extras: Sequence[str], parser: argparse.ArgumentParser) -> str:
    """``unrecognized arguments: ...`` naming, for a mistyped flag, the parser's closest one."""
    known = [option for action in parser._actions for option in action.option_strings]
    hints = []
    for extra in extras:
        if extra.startswith("--"):
            close = difflib.get_close_matches(extra.split("=", 1)[0], known, n=1, cutoff=0.6)
            if close:
                hints.append(f"did you mean {close[0]} for {extra.split('=', 1)[0]}?")
    return f"unrecognized arguments: {' '.join(extras)}" + (f": {' '.join(hints)}" if hints else "")


def build_parser() -> Parser:
    parser = Parser(
        prog="sdprior",
        description="Turn OpenStreetMap into SD-map priors for online HD-map generation.",
    )
    parser.add_argument("--version", action="version", version=f"sdprior {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        commands.add_command(subparsers, importlib.import_module(f"{commands.__name__}.{info.name}"))
    return parser


#: library parameter names -> the flags that set them, so a ConfigError names what the user typed.
#: A command module may add or override entries for itself with its own ``PARAMETER_FLAGS`` dict.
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
    "force": "--force",
    "max_samples": "--max-samples",
    "max_disk_gb": "--max-disk-gb",
    "max_memory_gb": "--max-memory-gb",
}


@cache
def _parameter_pattern(names: tuple[str, ...]) -> re.Pattern[str]:
    # a name inside a path or a file name (``/data/seed/x.npy``, ``seed.npy``) is not a parameter
    alternatives = "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))
    return re.compile(r"(?<![-\w/.\\])(" + alternatives + r")(?![\w/\\-]|\.\w)")


def flag_message(message: str, extra: Mapping[str, str] | None = None) -> str:
    """A library message with its parameter names replaced by the command's flags (``range_m`` -> ``--range``);
    ``extra``: a command's own entries (see :data:`PARAMETER_FLAGS`)."""
    table = {**PARAMETER_FLAGS, **(extra or {})}
    return _parameter_pattern(tuple(table)).sub(lambda m: table[m.group(1)], message)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (far poses, skipped ways...) as one line each, like errors."""
    print(f"sdprior: warning: {first_line(message)}", file=file or sys.stderr)


def _fail(message: str) -> int:
    print(f"sdprior: error: {message}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    warnings.showwarning = _show_warning
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except ConfigError as exc:  # argparse's own errors (Parser.error): already worded with flags
        return _fail(first_line(exc))
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    extra: Any = getattr(args, "parameter_flags", None)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        return _fail(flag_message(first_line(exc), extra))
    except SdpriorError as exc:
        return _fail(first_line(exc))
    except KeyboardInterrupt:
        print("sdprior: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except MemoryError:
        return _fail(
            "not enough memory for this job; use fewer poses per call, a smaller --range "
            "or a coarser --res (or build a cache, which works in chunks)"
        )
    except (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as exc:
        return _fail(f"{exc.strerror or exc}: {exc.filename}")
    except OSError as exc:  # a full disk, an unreachable file system...
        return _fail(f"{exc.strerror or first_line(exc)}" + (f": {exc.filename}" if exc.filename else ""))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
