"""Errors raised by pmapnet.

Every error a user can cause derives from :class:`PMapNetError`; its message is one line saying what is
wrong and how to fix it. The ``pmapnet`` command prints it as ``pmapnet: error: <message>`` and exits
with status 2, never with a traceback (errors of :mod:`sdprior`, :class:`sdprior.errors.SdpriorError`,
are reported the same way).
"""

from __future__ import annotations


class PMapNetError(Exception):
    """Base class of every user-facing pmapnet error (one-line message)."""


class ConfigError(PMapNetError, ValueError):
    """A bad run configuration: unknown key (named), bad value, conflicting flags."""


class DataError(PMapNetError):
    """A cache or cached BEV feature set that cannot be trained or evaluated on (no ``gt``, grids differ...)."""


class RunError(PMapNetError):
    """A run directory that cannot be used: exists without ``--resume``, missing, damaged checkpoint."""
