"""Errors raised by sdprior.

Every error a user can cause derives from :class:`SdpriorError`. Its message is a single line that says
what is wrong and, where possible, how to fix it; the command-line tools print it as
``sdprior: error: <message>`` and exit with status 2, never with a traceback.
"""

from __future__ import annotations


class SdpriorError(Exception):
    """Base class of every user-facing sdprior error (one-line message)."""


class InputFileError(SdpriorError):
    """An input file is missing, unreadable, of an unknown format, truncated or corrupt."""


class OutputError(SdpriorError):
    """An output cannot be written (unwritable directory, existing file of the wrong kind...)."""


class CityError(SdpriorError):
    """Unknown city name, or an invalid user-defined city definition."""


class FrameError(SdpriorError):
    """Unknown or inapplicable map frame, or coordinates that cannot be converted."""


class EmptyResultError(SdpriorError):
    """A job selected nothing (e.g. an OSM file with no road inside the city)."""


class PoseError(SdpriorError):
    """Invalid ego poses (NaN/inf values, wrong shape, unreadable pose file)."""


class DatasetError(SdpriorError):
    """A dataset (nuScenes dataroot, Argoverse 2 log) is missing tables, tokens or files."""


class HDMapError(SdpriorError):
    """An HD map cannot be read (unknown version, missing layers...)."""


class CacheError(SdpriorError):
    """A training cache is inconsistent, corrupt or was built with another configuration."""


class ShapeMismatchError(SdpriorError):
    """Arrays that must agree in shape do not (e.g. prediction vs ground truth)."""


class ConfigError(SdpriorError, ValueError):
    """A bad argument value (range, resolution, thickness, channel mode, bands, thresholds, noise...).

    The message names the library parameter (``range_m``, ``resolution``...); the command-line tools
    map parameter names to their flags (see ``cli/``).
    """


class CategoryError(ConfigError):
    """Unknown preset or highway category."""


def first_line(message: object) -> str:
    """The first non-empty line of ``str(message)`` (an exception or a text), or its class name if empty."""
    text = str(message)
    for line in text.splitlines():
        if line.strip():
            return line.strip()
    return type(message).__name__ if isinstance(message, BaseException) else ""
