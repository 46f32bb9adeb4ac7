"""Scene selections of a nuScenes dataroot: the official splits (``train``, ``val``, ``mini_val``...) and
scene lists of your own (one scene name or token a line), each turned into the samples it selects.

The official lists are data, ``sdprior/_data/nuscenes_splits.json``: copied unchanged from the nuScenes
devkit's ``python-sdk/nuscenes/utils/splits.py`` (``nutonomy/nuscenes-devkit``, Apache-2.0; the file
records the commit, :func:`splits_source`) by ``sdprior/_data/make_nuscenes_splits.py``. A split is a
list of scene *names*: train/val/test 700/150/150, mini_train/mini_val 8/2 (both subsets of trainval:
two mini_train scenes are val scenes), train_detect/train_track the two halves of train.

Selecting a split from a dataroot that holds only some of its scenes (``val`` from ``v1.0-mini``, a
custom dataroot) selects those scenes with a :class:`SceneSelectionWarning` saying how many; none of
them is an error. A scene list (:func:`select_scene_list`, e.g. the geographically disjoint splits of
Lilja et al., ``LiljaAdam/geographical-splits``) must name scenes of the dataroot only: one it lacks is
an error naming the first few. Either way the samples come in the dataroot's scene order (scene.json,
then timestamp), so the same scenes always give the same samples in the same order.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError, DatasetError, InputFileError, SdpriorError

if TYPE_CHECKING:
    from .nuscenes import NuScenesPoses

#: the split lists, package data beside the script that regenerates them
SPLITS_FILE = "nuscenes_splits.json"

#: names shown in a message before "..."
_SHOWN = 5


class SceneSelectionWarning(UserWarning):
    """A selection is narrower than asked: a split only partly in the dataroot, a scene listed twice."""


@cache
def _document() -> dict[str, Any]:
    from importlib import resources

    resource = resources.files("sdprior") / "_data" / SPLITS_FILE
    try:
        document = json.loads(resource.read_text(encoding="utf-8"))
        splits = document["splits"]
        if not (isinstance(splits, dict) and all(isinstance(v, list) for v in splits.values())):
            raise TypeError("splits is not a table of lists")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SdpriorError(
            f"the nuScenes split lists (sdprior/_data/{SPLITS_FILE}) are missing or damaged in this installation "
            f"({type(exc).__name__}); reinstall sdprior"
        ) from None
    return document


def split_names() -> tuple[str, ...]:
    """The official split names, in the devkit's order: train, val, test, mini_train, mini_val, train_detect,
    train_track."""
    return tuple(_document()["splits"])


def split_scenes(split: str) -> list[str]:
    """The scene names of an official split; :class:`ConfigError` listing the known ones for another name."""
    splits = _document()["splits"]
    if split not in splits:
        raise ConfigError(
            f"unknown nuScenes split {split!r} (known: {', '.join(splits)}); for another split, list its scenes "
            "in a file (one scene name or token a line) and give it as scenes_file"
        )
    return list(splits[split])


def split_version(split: str) -> str:
    """The nuScenes version whose dataroot holds every scene of ``split`` (``v1.0-trainval`` for val)."""
    split_scenes(split)
    return str(_document()["versions"][split])


def splits_source() -> dict[str, str]:
    """Where the lists come from: ``repository``, ``path``, ``commit``, ``blob``, ``sha256``, ``url``."""
    return dict(_document()["source"])


def official_split_of(scene: str) -> str | None:
    """``train``, ``val`` or ``test``: the split of the 1000 nuScenes scenes that names ``scene``, or ``None``."""
    splits = _document()["splits"]
    return next((name for name in ("train", "val", "test") if scene in splits[name]), None)


@dataclass(frozen=True)
class SceneSelection:
    """Scenes of a dataroot and their samples: ``scenes`` (names) and ``sample_tokens`` in scene order,
    with what selected them (``split`` and its size, or ``scenes_file`` and its sha256)."""

    scenes: list[str]
    sample_tokens: list[str]
    split: str | None = None
    split_size: int | None = None
    scenes_file: str | None = None
    scenes_file_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: what a cache manifest records (``split`` with its size and source, or ``scenes_file``
        with its sha256; ``scenes``)."""
        record: dict[str, Any] = {"split": self.split, "scenes_file": None}
        if self.split is not None:
            source = splits_source()
            record["split_scenes"] = self.split_size
            record["split_source"] = f"{source['repository']}@{source['commit']}:{source['path']}"
        if self.scenes_file is not None:
            record["scenes_file"] = {"path": self.scenes_file, "sha256": self.scenes_file_sha256}
        record["scenes"] = list(self.scenes)
        return record


def _where(poses: NuScenesPoses) -> str:
    names = poses.scene_names()
    shown = f": {', '.join(names)}" if len(names) <= _SHOWN else ""
    return f"{poses.dataroot} ({poses.version}, {len(names)} scene{'s' if len(names) != 1 else ''}{shown})"


def select_split(poses: NuScenesPoses, split: str) -> SceneSelection:
    """The scenes of the official ``split`` that ``poses``' dataroot holds, and their samples.

    Some of them missing: a :class:`SceneSelectionWarning` with the count; none there:
    :class:`DatasetError`; an unknown split name: :class:`ConfigError` listing the known ones."""
    wanted = set(split_scenes(split))
    present = [name for name in poses.scene_names() if name in wanted]
    if not present:
        raise DatasetError(
            f"none of the {len(wanted)} scenes of split {split!r} is in {_where(poses)}; "
            f"split {split!r} is of {split_version(split)}"
        )
    tokens = poses.scenes_sample_tokens(present)
    if len(present) < len(wanted):
        warnings.warn(
            SceneSelectionWarning(
                f"{len(present)} of the {len(wanted)} scenes of split {split!r} {'is' if len(present) == 1 else 'are'} "
                f"in {poses.dataroot} "
                f"({poses.version}); selecting their {len(tokens)} samples (the whole split is in "
                f"{split_version(split)})"
            ),
            stacklevel=2,
        )
    return SceneSelection(present, tokens, split=split, split_size=len(wanted))


def read_scene_list(path: str | Path) -> list[tuple[int, str]]:
    """(line number, entry) of each scene a scene-list file names: one scene name or token a line; blank
    lines and ``#`` comments (whole lines or line ends) are ignored. :class:`InputFileError` for a file
    that is missing, not UTF-8 text, names no scene, or has a line of several words."""
    return _scene_list(Path(path))[0]


def _scene_list(path: Path) -> tuple[list[tuple[int, str]], str]:
    """:func:`read_scene_list` and the sha256 of the bytes it read."""
    try:
        data = path.read_bytes()
        text = data.decode("utf-8-sig")
    except FileNotFoundError:
        raise InputFileError(f"scene list not found: {path}") from None
    except IsADirectoryError:
        raise InputFileError(f"{path} is a directory; the scene list is a text file, one scene a line") from None
    except OSError as exc:
        raise InputFileError(f"cannot read scene list {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputFileError(
            f"{path} is not a UTF-8 text file (a scene list has one scene name or token a line)"
        ) from None
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        if len(entry.split()) > 1:
            raise InputFileError(
                f"{path}:{number}: {entry[:60]!r} holds several words; a scene list has one scene name or token a line"
            )
        entries.append((number, entry))
    if not entries:
        raise InputFileError(
            f"{path} names no scene (one scene name or token a line; blank lines and # comments are ignored)"
        )
    return entries, hashlib.sha256(data).hexdigest()


def select_scene_list(poses: NuScenesPoses, path: str | Path) -> SceneSelection:
    """The scenes a scene-list file names (see :func:`read_scene_list`; names or tokens) and their samples.

    A scene the dataroot lacks is a :class:`DatasetError` naming the first few (with their line numbers,
    and the official split of those that are nuScenes scenes of another version); a scene listed twice is
    selected once, with a :class:`SceneSelectionWarning`."""
    path = Path(path)
    entries, digest = _scene_list(path)
    names = poses.scene_names()
    by_key = {**dict(zip(poses.scene_tokens(), names)), **{name: name for name in names}}
    chosen: dict[str, int] = {}  # scene name -> line that named it first
    unknown: list[tuple[int, str]] = []
    twice: list[str] = []  # "scene-0061 (lines 2, 3)"
    for number, entry in entries:
        name = by_key.get(entry)
        if name is None:
            unknown.append((number, entry))
        elif name in chosen:
            twice.append(f"{name} (lines {chosen[name]}, {number})")
        else:
            chosen[name] = number
    if unknown:
        shown = ", ".join(f"{entry} (line {number})" for number, entry in unknown[:_SHOWN])
        more = ", ..." if len(unknown) > _SHOWN else ""
        raise DatasetError(
            f"{path}: {len(unknown)} of its {len(entries)} scenes are not in {_where(poses)}: "
            f"{shown}{more}{_elsewhere_hint([entry for _, entry in unknown])}"
        )
    if twice:
        warnings.warn(
            SceneSelectionWarning(
                f"{path} names {len(twice)} scene{'s' if len(twice) > 1 else ''} more than once "
                f"({', '.join(twice[:_SHOWN])}{', ...' if len(twice) > _SHOWN else ''}); each is selected once"
            ),
            stacklevel=2,
        )
    present = [name for name in names if name in chosen]
    return SceneSelection(
        present,
        poses.scenes_sample_tokens(present),
        scenes_file=str(path.absolute()),
        scenes_file_sha256=digest,
    )


def _elsewhere_hint(missing: list[str]) -> str:
    """'; 25 of them are nuScenes test scenes (v1.0-test)' for names of scenes of other versions."""
    counts: dict[str, int] = {}
    for scene in missing:
        split = official_split_of(scene)
        if split is not None:
            counts[split] = counts.get(split, 0) + 1
    if not counts:
        return ""
    parts = []
    for split, n in counts.items():
        scenes = "is a nuScenes {} scene" if n == 1 else "are nuScenes {} scenes"
        parts.append(f"{n} {scenes.format(split)} ({split_version(split)})")
    return f"; of them, {', '.join(parts)}"
