"""The one table of built-in BEV sources and fusion modes, and the resolver of plug-ins (torch-free).

``model.bev_source`` and ``model.fusion`` name an entry of :data:`BEV_SOURCES` / :data:`FUSIONS`, or a
plug-in class as ``module:Class`` (any importable module: ``my_encoders:LidarBEV``). The tables hold
``"module:attribute"`` strings, so reading or validating a configuration imports nothing (no torch);
:func:`resolve` imports the class when a model is built.

To add a built-in: write its module (``pmapnet/models/bev/<name>.py`` with a :class:`pmapnet.BEVSource`
subclass, or ``pmapnet/models/fusion/<name>.py`` with a :class:`pmapnet.models.fusion.Fusion`
subclass) and add one line here. A plug-in needs no change to the package at all.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from typing import Any

from sdprior.errors import first_line

from .errors import PluginError

#: built-in BEV sources: name -> "module:class" (see :mod:`pmapnet.models.bev`)
BEV_SOURCES: dict[str, str] = {
    "cached": "pmapnet.models.bev.cached:CachedBEV",
    "sd-only": "pmapnet.models.bev.sd_only:SDOnlyBEV",
    "observed": "pmapnet.models.bev.simulated:SimulatedObservation",
    "lidar": "pmapnet.models.bev.pointpillars:PointPillarsBEV",
    "camera": "pmapnet.models.bev.camera:CameraBEV",
}

#: joins the parts of a combined BEV source (``lidar+observed``: their channels concatenated)
BEV_JOIN = "+"

#: built-in SD fusion modes: name -> "module:class" (see :mod:`pmapnet.models.fusion`)
FUSIONS: dict[str, str] = {
    "none": "pmapnet.models.fusion.none:NoFusion",
    "concat": "pmapnet.models.fusion.concat:ConcatFusion",
    "cnn-concat": "pmapnet.models.fusion.cnn_concat:CNNConcatFusion",
    "cross-attn": "pmapnet.models.fusion.cross_attn:CrossAttentionFusion",
}

_PLUGIN = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")

#: what each table is called in messages
_WHAT = {id(BEV_SOURCES): "BEV source", id(FUSIONS): "fusion"}


def is_plugin(name: str) -> bool:
    """Whether ``name`` has the form of a plug-in reference, ``module:Class``."""
    return isinstance(name, str) and bool(_PLUGIN.match(name))


def bev_parts(name: str) -> tuple[str, ...]:
    """The sources a ``model.bev_source`` value names: ``"lidar+observed"`` -> ``("lidar", "observed")``
    (spaces around ``+`` ignored); one source -> a 1-tuple."""
    if not isinstance(name, str):
        return (name,)
    return tuple(part.strip() for part in name.split(BEV_JOIN))


def plugin_parts(name: str) -> tuple[str, ...]:
    """The parts of a ``model.bev_source`` value that are plug-ins (``module:Class``), in order."""
    return tuple(part for part in bev_parts(name) if is_plugin(part))


def known(table: dict[str, str], name: object) -> bool:
    """Whether ``name`` is a built-in of ``table`` or has the form ``module:Class`` (nothing is imported)."""
    return isinstance(name, str) and (name in table or is_plugin(name))


def describe_choices(table: dict[str, str]) -> str:
    """``"cached, sd-only, observed, or module:Class"`` (for messages)."""
    return f"{', '.join(table)}, or module:Class (a plug-in)"


def resolve(table: dict[str, str], name: str, search: tuple[str, ...] = ()) -> Any:
    """The class ``name`` refers to (a built-in of ``table`` or a plug-in ``module:Class``), imported.

    A plug-in module is imported from ``sys.path``, else from the current directory, else from the
    directories in ``search`` (where a run recorded its plug-in's file), as ``python -m`` would.
    :class:`~pmapnet.errors.PluginError` (one line) for an unknown name (the known ones listed) or a
    plug-in that cannot be imported."""
    what = _WHAT.get(id(table), "entry")
    target = table.get(name)
    if target is None:
        if not is_plugin(name):
            raise PluginError(f"unknown {what} {name!r}; use one of: {describe_choices(table)}")
        target = name
    module_name, _, attribute = target.partition(":")
    try:
        obj: Any = _import(module_name, () if name in table else (os.getcwd(), *search))
    except ImportError as exc:
        raise PluginError(f"{what} {name!r}: cannot import module {module_name!r} ({first_line(exc)})") from None
    except Exception as exc:  # a plug-in module that fails while importing
        raise PluginError(
            f"{what} {name!r}: importing {module_name!r} failed ({type(exc).__name__}: {first_line(exc)})"
        ) from None
    for part in attribute.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{what} {name!r}: module {module_name!r} has no {attribute!r}") from None
    return obj


def _import(module_name: str, fallbacks: tuple[str, ...]) -> Any:
    """``importlib.import_module``, retried with each of ``fallbacks`` appended to ``sys.path``."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        top = module_name.partition(".")[0]
        if exc.name != top:
            raise
        for directory in fallbacks:
            if directory in sys.path or not os.path.isdir(directory):
                continue
            sys.path.append(directory)
            try:
                return importlib.import_module(module_name)
            except ModuleNotFoundError as again:
                sys.path.remove(directory)
                if again.name != top:
                    raise
        raise


def source_file(cls: type) -> str | None:
    """The file a plug-in class was imported from (recorded by a run), or None."""
    module = sys.modules.get(cls.__module__)
    path = getattr(module, "__file__", None)
    return os.path.abspath(path) if path else None


def reference(cls: type) -> str:
    """The ``module:Class`` reference of a class (what a run records for a plug-in instance)."""
    return f"{cls.__module__}:{cls.__qualname__}"
