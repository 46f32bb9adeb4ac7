"""The check before :meth:`merge` of the metric accumulators (ranks of a distributed run combine theirs)."""

from __future__ import annotations

from typing import Protocol

from ..errors import ConfigError


class Mergeable(Protocol):
    def _config(self) -> tuple[object, ...]:
        """The settings two instances must share to be merged."""
        ...


def check_mergeable(this: Mergeable, other: object, what: str, fields: str) -> None:
    """:class:`~sdprior.errors.ConfigError` unless ``other`` is of ``this``'s type with the same
    ``_config()``; the message names ``what`` differs (e.g. "IoU accumulators of different
    configurations") and the ``fields`` compared."""
    if not isinstance(other, type(this)):
        raise ConfigError(f"other must be an {type(this).__name__}; got {type(other).__name__}")
    if other._config() != this._config():
        raise ConfigError(f"other: cannot merge {what} ({fields}): {this._config()} vs {other._config()}")
