"""Regenerate ``nuscenes_splits.json`` (beside this script) from the nuScenes devkit's ``splits.py``.

Maintainer tool, not part of the library (the wheel leaves it out; no test runs it)::

    python sdprior/_data/make_nuscenes_splits.py CHECKOUT/python-sdk/nuscenes/utils/splits.py [--commit SHA]

``splits.py`` (repository ``nutonomy/nuscenes-devkit``) holds the official scene lists as Python literals.
This script reads it as text with :mod:`ast` -- the devkit is not imported and nothing is downloaded --,
evaluates only list literals, ``+``, ``list``, ``sorted`` and ``set`` over them (``train`` is
``list(sorted(set(train_detect + train_track)))``), checks the counts the devkit itself asserts or
documents (train/val/test 700/150/150 = 1000 distinct scenes, mini_train/mini_val 8/2) and writes the JSON
with its source: repository, path, commit, the file's git blob id and sha256, and the licence note.

The commit is ``--commit``, else ``git rev-parse HEAD`` of the checkout holding the file (refused when the
file differs from that commit). To read a commit without a work tree::

    git -C nuscenes-devkit show HEAD:python-sdk/nuscenes/utils/splits.py > /tmp/splits.py
    python sdprior/_data/make_nuscenes_splits.py /tmp/splits.py --commit "$(git -C nuscenes-devkit rev-parse HEAD)"
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPOSITORY = "nutonomy/nuscenes-devkit"
PATH_IN_REPOSITORY = "python-sdk/nuscenes/utils/splits.py"
LICENCE = (
    "The scene lists are copied unchanged from the nuScenes devkit (nutonomy/nuscenes-devkit, "
    "python-sdk/nuscenes/utils/splits.py), Copyright 2021 Motional, licensed under the Apache License, "
    "Version 2.0 (https://www.apache.org/licenses/LICENSE-2.0). The scenes themselves are nuScenes data "
    "(CC BY-NC-SA 4.0, https://www.nuscenes.org/terms-of-use); none is included here, only their names."
)

#: the splits, in the devkit's order (create_splits_scenes), and the nuScenes version each is of
#: (create_splits_logs in the same file: train/val/train_detect/train_track need a '*trainval' version,
#: mini_train/mini_val a '*mini' one, test a '*test' one)
SPLIT_VERSIONS = {
    "train": "v1.0-trainval",
    "val": "v1.0-trainval",
    "test": "v1.0-test",
    "mini_train": "v1.0-mini",
    "mini_val": "v1.0-mini",
    "train_detect": "v1.0-trainval",
    "train_track": "v1.0-trainval",
}

#: scene counts the devkit asserts or documents (create_splits_scenes: "700/150/150 scenes", "8/2 scenes")
EXPECTED_COUNTS = {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}

_FUNCTIONS = {"list": list, "sorted": sorted, "set": set}

OUT = Path(__file__).resolve().with_name("nuscenes_splits.json")


class SplitsError(Exception):
    """splits.py is not as expected (message: one line)."""


def _evaluate(node: ast.expr, names: dict[str, object], where: str) -> object:
    """A list literal, a name bound before, ``a + b`` or ``list/sorted/set(x)`` of those; nothing else."""
    if isinstance(node, ast.List | ast.Tuple):
        return ast.literal_eval(node)
    if isinstance(node, ast.Name) and node.id in names:
        return names[node.id]
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        left, right = _evaluate(node.left, names, where), _evaluate(node.right, names, where)
        return left + right  # type: ignore[operator]
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in _FUNCTIONS
        and len(node.args) == 1
        and not node.keywords
    ):
        return _FUNCTIONS[node.func.id](_evaluate(node.args[0], names, where))  # type: ignore[operator]
    raise SplitsError(f"{where}: unexpected expression {ast.unparse(node)!r}")


def read_splits(source: str, where: str = "splits.py") -> dict[str, list[str]]:
    """The split lists of splits.py's text, in :data:`SPLIT_VERSIONS` order, checked."""
    names: dict[str, object] = {}
    for statement in ast.parse(source, filename=where).body:
        if not (isinstance(statement, ast.Assign) and len(statement.targets) == 1):
            continue
        target = statement.targets[0]
        if isinstance(target, ast.Name) and target.id in SPLIT_VERSIONS:
            names[target.id] = _evaluate(statement.value, names, f"{where}:{statement.lineno}")
    missing = [name for name in SPLIT_VERSIONS if name not in names]
    if missing:
        raise SplitsError(f"{where}: no list {', '.join(missing)}")
    splits: dict[str, list[str]] = {}
    for name in SPLIT_VERSIONS:
        scenes = names[name]
        if not (isinstance(scenes, list) and all(isinstance(s, str) and s for s in scenes)):
            raise SplitsError(f"{where}: {name} is not a list of scene names")
        if len(set(scenes)) != len(scenes):
            raise SplitsError(f"{where}: {name} names a scene twice")
        splits[name] = scenes
    for name, count in EXPECTED_COUNTS.items():
        if len(splits[name]) != count:
            raise SplitsError(f"{where}: {name} has {len(splits[name])} scenes, not {count}")
    every = splits["train"] + splits["val"] + splits["test"]
    if len(set(every)) != 1000:
        raise SplitsError(f"{where}: train + val + test are {len(set(every))} distinct scenes, not 1000")
    if splits["train"] != sorted(set(splits["train_detect"]) | set(splits["train_track"])):
        raise SplitsError(f"{where}: train is not train_detect + train_track")
    if not set(splits["mini_train"] + splits["mini_val"]) <= set(splits["train"] + splits["val"]):
        raise SplitsError(f"{where}: the mini scenes are not all trainval scenes")
    return splits


def git_blob_id(data: bytes) -> str:
    """The git object id of a file of these bytes (``git hash-object``)."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _git(directory: Path, *args: str) -> str:
    done = subprocess.run(["git", "-C", str(directory), *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SplitsError(f"git {' '.join(args)} in {directory}: {done.stderr.strip() or 'failed'}")
    return done.stdout.strip()


def checkout_commit(path: Path) -> str:
    """HEAD of the git checkout holding ``path``; :class:`SplitsError` if the file differs from it."""
    directory = path.resolve().parent
    commit = _git(directory, "rev-parse", "HEAD")
    relative = _git(directory, "ls-files", "--full-name", "--error-unmatch", path.name)
    if _git(directory, "rev-parse", f"HEAD:{relative}") != git_blob_id(path.read_bytes()):
        raise SplitsError(f"{path} differs from {relative} at commit {commit}; give --commit or check it out clean")
    return commit


def document(splits: dict[str, list[str]], data: bytes, commit: str) -> dict[str, object]:
    return {
        "format": "sdprior-nuscenes-splits",
        "format_version": 1,
        "source": {
            "repository": REPOSITORY,
            "path": PATH_IN_REPOSITORY,
            "commit": commit,
            "blob": git_blob_id(data),
            "sha256": hashlib.sha256(data).hexdigest(),
            "url": f"https://github.com/{REPOSITORY}/blob/{commit}/{PATH_IN_REPOSITORY}",
        },
        "licence": LICENCE,
        "generated_by": "sdprior/_data/make_nuscenes_splits.py",
        "versions": dict(SPLIT_VERSIONS),
        "splits": splits,
    }


def write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; a package data file is world-readable
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("splits_py", type=Path, help=f"{PATH_IN_REPOSITORY} of a {REPOSITORY} checkout")
    parser.add_argument("--commit", help="the devkit commit the file is of (default: HEAD of its checkout)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"JSON to write (default: {OUT.name} beside this script)")
    args = parser.parse_args(argv)
    try:
        data = args.splits_py.read_bytes()
        splits = read_splits(data.decode("utf-8"), str(args.splits_py))
        commit = args.commit or checkout_commit(args.splits_py)
        if len(commit) != 40 or any(c not in "0123456789abcdef" for c in commit):
            raise SplitsError(f"--commit must be a full 40-digit lower-case commit id, not {commit!r}")
    except (OSError, UnicodeDecodeError, SyntaxError, SplitsError) as exc:
        print(f"make_nuscenes_splits: error: {exc}", file=sys.stderr)
        return 2
    write_atomic(args.out, json.dumps(document(splits, data, commit), indent=1) + "\n")
    counts = ", ".join(f"{name} {len(scenes)}" for name, scenes in splits.items())
    print(f"{args.out}: {counts} scenes from {REPOSITORY}@{commit[:7]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
