"""The one set of config validators and the generic table behaviour every config dataclass shares.

A config table is a frozen dataclass deriving from :class:`Table` with a class attribute ``TABLE``, its
dotted name in a run configuration (``"train"``, ``"model.observed"``, ``"mae.mask"``...). Validators
take the table and the field name and raise :class:`~pmapnet.errors.ConfigError` whose message starts
with the full dotted key (``train.batch_size must be a positive integer; got 0``) and whose ``key``
attribute is that key (the command line maps keys to its flags, :mod:`pmapnet.cli.args`).

:class:`Table` gives every table, generically: ``to_dict`` (nested tables as nested dicts, tuples as
lists: TOML/JSON-ready), ``from_dict`` (unknown keys refused naming them and the known ones, nested
tables converted, lists read as tuples, renamed keys of older versions accepted) and ``replace``
(nested tables may be given as mappings of the fields to change). Number checks reuse sdprior's
validators (:func:`sdprior.grid.positive_int` ...), re-raised as pmapnet's ConfigError.

Torch-free, like the whole :mod:`pmapnet.config` package.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

from sdprior import grid as _sdprior_validators
from sdprior.errors import ConfigError as SdpriorConfigError

from ..errors import ConfigError

T = TypeVar("T", bound="Table")


def _key(table: type | object, name: str) -> str:
    prefix = getattr(table, "TABLE", "")
    return f"{prefix}.{name}" if prefix else name


def fail(table: type | object, name: str, detail: str) -> ConfigError:
    """A :class:`ConfigError` for field ``name`` of ``table``: ``"<table>.<name> <detail>"``."""
    key = _key(table, name)
    return ConfigError(f"{key}{'' if detail.startswith(':') else ' '}{detail}", key=key)


def _sdprior(check: Any, table: object, name: str, value: object) -> Any:
    try:
        return check(_key(table, name), value)
    except SdpriorConfigError as exc:
        raise ConfigError(str(exc), key=_key(table, name)) from None


def positive_int(table: object, name: str) -> int:
    """Field ``name`` of ``table`` as an integer >= 1 (bools refused)."""
    return _sdprior(_sdprior_validators.positive_int, table, name, _no_bool(table, name))


def non_negative_int(table: object, name: str) -> int:
    """Field ``name`` of ``table`` as an integer >= 0 (bools refused)."""
    return _sdprior(_sdprior_validators.non_negative_int, table, name, _no_bool(table, name))


def positive_float(table: object, name: str) -> float:
    """Field ``name`` of ``table`` as a finite number > 0."""
    return _sdprior(_sdprior_validators.positive_float, table, name, getattr(table, name))


def non_negative_float(table: object, name: str) -> float:
    """Field ``name`` of ``table`` as a finite number >= 0."""
    return _sdprior(_sdprior_validators.non_negative_float, table, name, getattr(table, name))


def is_positive(value: object) -> bool:
    """Whether ``value`` is a finite number > 0 (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def int_at_least(table: object, name: str, minimum: int) -> int:
    """Field ``name`` of ``table`` as an integer >= ``minimum``."""
    value = getattr(table, name)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise fail(table, name, f"must be an integer >= {minimum}; got {value!r}")
    return value


def float_in(
    table: object, name: str, low: float, high: float = math.inf, high_open: bool = False, value: object = None
) -> float:
    """Field ``name`` (or ``value`` when given) as a finite number in [low, high] (or [low, high))."""
    value = getattr(table, name) if value is None else value
    ok = False
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(float(value)):
        number = float(value)
        ok = low <= number and (number < high if high_open else number <= high)
    if not ok:
        bound = f"in [{low:g}, {high:g}{')' if high_open else ']'}" if math.isfinite(high) else f">= {low:g}"
        raise fail(table, name, f"must be a number {bound}; got {value!r}")
    return float(value)  # type: ignore[arg-type]


def choice(table: object, name: str, choices: tuple[str, ...]) -> str:
    """Field ``name`` as one of ``choices``."""
    value = getattr(table, name)
    if value not in choices:
        raise fail(table, name, f": unknown value {value!r}; use one of: {', '.join(choices)}")
    return value


def boolean(table: object, name: str) -> bool:
    """Field ``name`` as true or false (no 0/1)."""
    value = getattr(table, name)
    if not isinstance(value, bool):
        raise fail(table, name, f"must be true or false; got {value!r}")
    return value


def text(table: object, name: str, what: str = "a string") -> str:
    """Field ``name`` as a string."""
    value = getattr(table, name)
    if not isinstance(value, str):
        raise fail(table, name, f"must be {what}; got {value!r}")
    return value


def _no_bool(table: object, name: str) -> object:
    value = getattr(table, name)
    if isinstance(value, bool):
        raise fail(table, name, f"must be an integer, not true/false; got {value!r}")
    return value


def setfield(table: object, name: str, value: Any) -> None:
    """Normalise a field of a frozen dataclass in ``__post_init__``."""
    object.__setattr__(table, name, value)


class Table:
    """Generic behaviour of a config table (see the module docstring); subclasses are frozen dataclasses."""

    #: the table's dotted name in a run configuration
    TABLE: ClassVar[str] = ""
    #: keys of older versions -> their current names (read by :meth:`from_dict`)
    RENAMED: ClassVar[Mapping[str, str]] = {}

    def to_dict(self) -> dict[str, Any]:
        """``{field: value}``, nested tables as dicts and tuples as lists (TOML/JSON-ready)."""
        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
        """The table from a mapping (missing keys take the defaults); unknown keys raise
        :class:`ConfigError` naming the key and the known ones; renamed keys of older versions are read."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"[{cls.TABLE}] must be a table of keys; got {data!r}", key=cls.TABLE)
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        values: dict[str, Any] = {}
        for key, value in data.items():
            name = cls.RENAMED.get(key, key)
            f = fields.get(name)
            if f is None:
                raise ConfigError(
                    f"unknown config key {_key(cls, key)} (known in [{cls.TABLE}]: {', '.join(sorted(fields))})",
                    key=_key(cls, key),
                )
            nested = table_type(f)
            if nested is not None and isinstance(value, Mapping):
                value = nested.from_dict(value)
            elif isinstance(value, list):
                value = tuple(value)
            values[name] = value
        return cls(**values)

    def replace(self: T, **changes: Any) -> T:
        """A copy with ``changes`` (validated); a nested table may be given as a mapping of its fields to change."""
        fields = {f.name: f for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        for name, value in list(changes.items()):
            if name not in fields:
                raise ConfigError(
                    f"unknown config key {_key(self, name)} (known in [{self.TABLE}]: {', '.join(sorted(fields))})",
                    key=_key(self, name),
                )
            current = getattr(self, name)
            if isinstance(current, Table) and isinstance(value, Mapping):
                changes[name] = current.replace(**value)
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


def table_type(f: dataclasses.Field) -> type[Table] | None:
    """The table class of a nested-table field (its default is a :class:`Table`), else None."""
    if f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
        if isinstance(default, Table):
            return type(default)
    return None


def nested(table: object, name: str, kind: type[Table]) -> None:
    """``__post_init__`` of a table with nested table ``name``: a mapping becomes ``kind``; anything else
    that is not a ``kind`` is refused."""
    value = getattr(table, name)
    if isinstance(value, Mapping):
        setfield(table, name, kind.from_dict(value))
    elif not isinstance(value, kind):
        raise fail(table, name, f"must be a table ([{kind.TABLE}]); got {type(value).__name__}")


def plain(value: Any) -> Any:
    """Tables -> dicts, tuples -> lists, recursively (for TOML/JSON)."""
    if isinstance(value, Table):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value
