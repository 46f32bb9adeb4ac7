"""One module per ``sdprior`` sub-command; the command's name is the module's, ``_`` written ``-``.

Each module defines::

    HELP                  its line in ``sdprior --help``
    DESCRIPTION           (optional) the text of ``sdprior NAME --help``
    FORMATTER_CLASS       (optional) the argparse help formatter of its parser
    add_arguments(parser) adds its options to its ``argparse.ArgumentParser``
    run(args)             runs it on the parsed arguments and returns the exit status
    PARAMETER_FLAGS       (optional) library parameter -> flag entries of its own, added to (or
                          replacing those of) :data:`cli.sdprior.PARAMETER_FLAGS` in its messages

:mod:`cli.sdprior` discovers the modules here and adds each with :func:`add_command`, so a new
command is a new file.
"""

from __future__ import annotations

import argparse
from types import ModuleType


def add_command(subparsers: argparse._SubParsersAction, module: ModuleType) -> argparse.ArgumentParser:
    """Add the sub-command that ``module`` defines (see the package docstring); returns its parser."""
    name = module.__name__.rsplit(".", 1)[-1].replace("_", "-")
    parser = subparsers.add_parser(
        name,
        help=module.HELP,
        description=getattr(module, "DESCRIPTION", None),
        formatter_class=getattr(module, "FORMATTER_CLASS", argparse.HelpFormatter),
    )
    module.add_arguments(parser)
    parser.set_defaults(func=module.run, parameter_flags=dict(getattr(module, "PARAMETER_FLAGS", {})))
    return parser
