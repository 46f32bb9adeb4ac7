"""Errors raised by pmapnet: one class per user cause.

Every error a user can cause derives from :class:`PMapNetError`; its message is one line saying what is
wrong and how to fix it, naming library parameters (``train.batch_size``), never command-line flags.
The ``pmapnet`` command prints it as ``pmapnet: error: <message>`` (mapping the parameters a flag set to
that flag, :mod:`pmapnet.cli.args`) and exits with status 2, never with a traceback (errors of
:mod:`sdprior`, :class:`sdprior.errors.SdpriorError`, are reported the same way).

Which to raise: a bad configuration value or combination → :class:`ConfigError`; a cache, BEV feature
set or batch the model cannot use → :class:`DataError`; a run directory or checkpoint that cannot be
used → :class:`RunError`; a training whose loss or gradients stop being finite → :class:`DivergedError`;
a training stopped by SIGINT / SIGTERM (after saving a checkpoint) → :class:`Interrupted`; a plug-in (``module:Class``) that cannot be imported or breaks its contract
→ :class:`PluginError`; a run model that cannot be exported for deployment (``pmapnet export``) →
:class:`ExportError`. Programming errors (wrong types passed from Python) stay ``TypeError``.
"""

from __future__ import annotations

from sdprior.errors import ConfigError as _SdpriorConfigError


class PMapNetError(Exception):
    """Base class of every user-facing pmapnet error (one-line message)."""


class ConfigError(PMapNetError, _SdpriorConfigError):
    """A bad run configuration: unknown key (named), bad value, conflicting settings.

    ``key``: the dotted config key at fault (``train.batch_size``), when there is one. It is also an
    :class:`sdprior.errors.ConfigError`: one configuration error class across both packages.
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class DataError(PMapNetError):
    """A cache or cached BEV feature set that cannot be trained or evaluated on (no ``gt``, grids differ...)."""


class RunError(PMapNetError):
    """A run directory that cannot be used: exists without resume, missing, damaged checkpoint or run.json."""


class PluginError(PMapNetError):
    """A plug-in BEV source or fusion (``module:Class``) that cannot be imported or breaks its contract."""


class DivergedError(PMapNetError):
    """Training diverged: a non-finite loss or gradient norm (the last good checkpoint is kept), or a run
    whose outputs are not finite."""


class Interrupted(PMapNetError):
    """A training stopped by a signal after writing a checkpoint at its current step; ``signal_name`` is
    ``SIGINT`` or ``SIGTERM`` (the command exits 130 or 143)."""

    def __init__(self, message: str, signal_name: str) -> None:
        super().__init__(message)
        self.signal_name = signal_name


class ExportError(PMapNetError):
    """A run model that cannot be exported: the exporter is missing or fails, or its program does not
    reproduce the model (``pmapnet export``, :mod:`pmapnet.export`)."""
