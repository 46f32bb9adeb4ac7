"""Command-line entry points of sdprior (``sdprior``).

This folder is installed as the package ``sdprior_cli`` (see ``pyproject.toml``), so the distribution
claims no generic ``cli`` import name: modules here import each other relatively (``from . import x``,
``from ..raster_args import y``), never as ``cli.x``. The tests import it from the work tree as ``cli``.
"""
