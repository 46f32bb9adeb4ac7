"""Atomic file output: write to a temporary beside the target, then rename over it.

A job that dies half-way never leaves a half-written output: either the old file (or nothing) or the
complete new one is there. Errors in creating the output become :class:`~sdprior.errors.OutputError`.

- :func:`atomic_path` and the ``*_atomic`` writers: one file.
- :class:`AtomicOutputs`: several files of one job, written together or not at all; the temporaries of
  a killed earlier run of the same targets are removed (:func:`remove_stale_outputs`).
- :func:`check_outputs`: before any work, every output has the extension of its format, no two
  outputs (nor an output and an input) are the same file, and each can be written.
- :func:`check_disk` / :func:`check_memory`: refuse, before it starts, a job whose estimated size exceeds
  the free disk space (:func:`free_disk_bytes`) or the available memory (:func:`available_memory_bytes`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TypeAlias

import numpy as np

from .errors import ConfigError, OutputError

PathLike: TypeAlias = "str | os.PathLike[str]"


@contextlib.contextmanager
def atomic_path(target: PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in ``target``'s directory; on success rename it to ``target``.

    On any exception the temporary file is removed and ``target`` is left untouched.
    """
    target = Path(target)
    directory = _directory(target)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix or ".tmp", dir=directory)
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the output ordinary permissions
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _directory(target: Path) -> Path:
    return target.parent if str(target.parent) else Path(".")


def write_bytes_atomic(target: PathLike, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(target: PathLike, obj: object) -> None:
    """Write ``obj`` as indented JSON to ``target`` atomically."""
    write_bytes_atomic(target, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode("utf-8"))


def save_npy_atomic(target: PathLike, array: np.ndarray) -> None:
    """Save ``array`` in ``.npy`` format to ``target`` atomically (loadable with ``mmap_mode``)."""
    with atomic_path(target, suffix=".npy") as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.ascontiguousarray(array), allow_pickle=False)
        fh.flush()
        os.fsync(fh.fileno())


def check_writable(target: PathLike) -> None:
    """Fail early, before any long work, if ``target`` cannot be created."""
    target = Path(target)
    if target.is_dir():
        raise OutputError(f"cannot write {target}: it is a directory")
    probe = _directory(target)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {target}: directory {probe} is not writable")


# -- several outputs of one job ----------------------------------------------------------------------

#: name ending of a staging directory: ``.<target name>.<random>.partial`` beside the target
STAGING_SUFFIX = ".partial"
_LOCK = ".lock"
_PREVIOUS = ".previous"
# a staging directory without its lock file is being created, or was left by a run killed at once
_UNLOCKED_GRACE_S = 60.0


def same_file(a: PathLike, b: PathLike) -> bool:
    """Whether paths ``a`` and ``b`` name the same file (links followed; ``b`` need not exist)."""
    a, b = Path(a), Path(b)
    with contextlib.suppress(OSError):
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def check_outputs(
    outputs: Mapping[str, tuple[PathLike | None, Sequence[str]]], inputs: Mapping[str, PathLike | None] | None = None
) -> dict[str, Path]:
    """Check a job's outputs before any work; returns ``{label: path}`` of those given.

    ``outputs``: label (how messages name the output, e.g. ``--out``) -> (path or ``None`` when not
    wanted, the name endings its format allows, e.g. ``(".npy",)``). ``inputs``: label -> path of the
    job's input files. Raises :class:`~sdprior.errors.OutputError` when an output has another ending,
    two outputs or an output and an input are the same file, or an output cannot be created. The
    temporaries that a killed earlier run left for these outputs are removed.
    """
    given = {label: Path(path) for label, (path, _) in outputs.items() if path is not None and str(path)}
    labels = list(given)
    for i, first in enumerate(labels):
        for second in labels[i + 1 :]:
            if same_file(given[first], given[second]):
                raise OutputError(
                    f"cannot write {given[second]}: {first} and {second} name the same file; "
                    "give each output its own name"
                )
    for label, path in given.items():
        for in_label, source in (inputs or {}).items():
            if source is not None and str(source) and Path(source).is_file() and same_file(path, source):
                raise OutputError(f"cannot write {path}: {label} is the input {in_label}; give the output another name")
    for label, path in given.items():
        suffixes = tuple(s.lower() for s in outputs[label][1])
        if suffixes and path.suffix.lower() not in suffixes:
            raise OutputError(
                f"cannot write {path}: {label} is written as {suffixes[0]}; give a name ending in "
                + " or ".join(suffixes)
                + (f" (not {path.suffix})" if path.suffix else "")
            )
        check_writable(path)
    remove_stale_outputs(given.values())
    return given


def _staging_dirs(target: Path) -> list[Path]:
    import glob

    directory = _directory(target)
    if not directory.is_dir():
        return []
    pattern = str(directory / f".{glob.escape(target.name)}.*{STAGING_SUFFIX}")
    return [Path(p) for p in glob.glob(pattern)]


def remove_stale_outputs(targets: Iterable[PathLike]) -> list[Path]:
    """Remove the staging directories that killed runs of :class:`AtomicOutputs` left for ``targets``;
    returns them. A directory a live run holds (its lock file is locked) is left alone."""
    removed = []
    for target in targets:
        for staging in _staging_dirs(Path(target)):
            if _is_stale(staging):
                shutil.rmtree(staging, ignore_errors=True)
                removed.append(staging)
    return removed


def _is_stale(staging: Path) -> bool:
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no locks, so only old directories are stale
        return time.time() - staging.stat().st_mtime > 86400
    try:
        fd = os.open(staging / _LOCK, os.O_RDONLY)
    except FileNotFoundError:
        try:
            return time.time() - staging.stat().st_mtime > _UNLOCKED_GRACE_S
        except OSError:
            return False
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # held by a live run
        return False
    else:
        return True
    finally:
        os.close(fd)  # also drops the probe's lock


class AtomicOutputs:
    """The output files of one job, written together or not at all.

    ::

        with AtomicOutputs([out_npy, out_png]) as staged:
            np.save(staged[out_npy], array)        # write each output to staged[target]
            cv2.imwrite(str(staged[out_png]), image)
        # here both are in place; after an exception neither has changed

    ``targets`` may hold ``None`` (an output not wanted; ignored). ``staged[target]`` is a path with the
    target's own name inside a hidden staging directory ``.<name>.<random>.partial`` beside it (same
    file system, so the final rename is atomic). On leaving the block without an exception every staged
    file is renamed onto its target; should one rename fail, the targets already replaced get their
    previous content back (or are removed when there was none). On an exception the staged files are
    deleted and no target changes. Every staging directory is locked while its run lives; the
    directories of killed runs are removed when a later run of the same targets starts.
    """

    def __init__(self, targets: Iterable[PathLike | None]) -> None:
        self.targets = [Path(t) for t in targets if t is not None and str(t)]
        self._staged: dict[Path, Path] = {}
        self._locks: list[tuple[Path, int]] = []
        self._made: list[Path] = []  # directories created for the outputs, removed again on failure

    def __enter__(self) -> AtomicOutputs:
        remove_stale_outputs(self.targets)
        try:
            for target in self.targets:
                self._staged[target] = self._stage(target) / target.name
        except BaseException:
            self._discard()
            raise
        return self

    def __getitem__(self, target: PathLike) -> Path:
        try:
            return self._staged[Path(target)]
        except KeyError:
            raise KeyError(f"{target} is not an output of this job") from None

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        committed = False
        try:
            if exc_type is None:
                self._commit()
                committed = True
        finally:
            self._discard()
            if not committed:
                for directory in reversed(self._made):
                    with contextlib.suppress(OSError):
                        directory.rmdir()  # only while empty

    def _stage(self, target: Path) -> Path:
        directory = _directory(target)
        missing = [d for d in (directory, *directory.parents) if not d.exists()]
        try:
            directory.mkdir(parents=True, exist_ok=True)
            self._made += reversed(missing)
            staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=STAGING_SUFFIX, dir=directory))
            fd = os.open(staging / _LOCK, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as exc:
            raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
        self._locks.append((staging, fd))
        with contextlib.suppress(ImportError):
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX)
        return staging

    def _commit(self) -> None:
        with _locked_directories({_directory(t) for t in self._staged}):
            self._rename_all()

    def _rename_all(self) -> None:
        done: list[tuple[Path, Path | None]] = []
        current = None
        try:
            for target, staged in self._staged.items():
                current = target
                if not staged.is_file():
                    raise OutputError(f"cannot write {target}: nothing was written to it")
                _fsync(staged)
                previous = _keep_previous(target, staged.parent / _PREVIOUS)
                os.replace(staged, target)
                done.append((target, previous))
        except BaseException as exc:
            for target, previous in reversed(done):  # undo: the outputs stay as they were
                with contextlib.suppress(OSError):
                    if previous is not None:
                        os.replace(previous, target)
                    else:
                        target.unlink()
            if isinstance(exc, OSError):
                raise OutputError(f"cannot write {current}: {exc.strerror or exc}") from None
            raise

    def _discard(self) -> None:
        for staging, fd in self._locks:
            shutil.rmtree(staging, ignore_errors=True)
            os.close(fd)
        self._locks.clear()
        self._staged.clear()


@contextlib.contextmanager
def _locked_directories(directories: Iterable[Path]) -> Iterator[None]:
    """Hold an exclusive ``flock`` on each directory (in path order, so two jobs cannot deadlock): two jobs
    committing outputs into the same directories do it one after the other, so the files one job leaves
    are all its own. Where directories cannot be locked the commit goes on unlocked."""
    held = []
    try:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            fcntl = None  # type: ignore[assignment]
        for directory in sorted({d.resolve() for d in directories}):
            if fcntl is None:
                break
            try:
                fd = os.open(directory, os.O_RDONLY)
            except OSError:
                continue
            held.append(fd)
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        for fd in held:
            os.close(fd)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _keep_previous(target: Path, keep: Path) -> Path | None:
    """A hard link ``keep`` to ``target``'s current file (to restore it), or ``None`` if there is none
    or the file system cannot link."""
    if not target.is_file():
        return None
    try:
        os.link(target, keep)
    except OSError:
        return None
    return keep


def open_npy(path: PathLike, shape: Sequence[int], dtype: np.dtype | type | str) -> np.ndarray:
    """A new ``.npy`` file at ``path`` of ``shape`` and ``dtype`` (zeros), memory-mapped for writing.

    Fill it, then :func:`close_npy` it; arrays of no element are kept in memory and saved by
    :func:`close_npy` (a file of zero bytes cannot be mapped).
    """
    shape = tuple(int(s) for s in shape)
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype=dtype)
    try:
        return np.lib.format.open_memmap(Path(path), mode="w+", dtype=np.dtype(dtype), shape=shape)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def close_npy(path: PathLike, array: np.ndarray) -> None:
    """Finish an array from :func:`open_npy`: flush the memory map (or save the empty array)."""
    if isinstance(array, np.memmap):
        array.flush()  # the mapping itself goes with the last reference to the array
    else:
        with open(path, "wb") as fh:
            np.save(fh, array, allow_pickle=False)


def npy_bytes(shape: Sequence[int], dtype: np.dtype | type | str) -> int:
    """Size in bytes of a ``.npy`` file holding an array of ``shape`` and ``dtype`` (header included)."""
    return int(np.prod([int(s) for s in shape], dtype=np.float64) * np.dtype(dtype).itemsize) + 128


# -- resources ---------------------------------------------------------------------------------------


def format_bytes(n: float) -> str:
    """``1234567`` -> ``"1.2 MB"`` (decimal units)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} PB"  # pragma: no cover


def available_memory_bytes() -> int:
    """Memory a new job can use, bytes: ``MemAvailable`` of ``/proc/meminfo`` (else free physical pages),
    capped by the cgroup's memory limit minus its usage where one is set."""
    available = None
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                available = int(line.split()[1]) * 1024
                break
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            available = 1 << 62  # unknown: do not refuse anything
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        with contextlib.suppress(OSError, ValueError):
            limit = int(Path(limit_file).read_text().strip())
            if limit < 1 << 60:
                available = min(available, max(0, limit - int(Path(usage_file).read_text().strip())))
    return int(available)


def free_disk_bytes(path: PathLike) -> int:
    """Free bytes on the file system where ``path`` (a file that may not exist yet) would be written."""
    probe = Path(path)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if probe.is_file():
        probe = probe.parent
    return int(shutil.disk_usage(probe).free)


#: share of the available memory a job may plan to use
MEMORY_SHARE = 0.9


def check_memory(need_bytes: float, what: str, hint: str) -> None:
    """:class:`~sdprior.errors.ConfigError` when ``need_bytes`` (an estimate) exceeds
    :data:`MEMORY_SHARE` of the available memory. The message: ``"<what> needs about X of memory but
    about Y is available; <hint>"``."""
    available = available_memory_bytes()
    if need_bytes > MEMORY_SHARE * available:
        raise ConfigError(
            f"{what} needs about {format_bytes(need_bytes)} of memory but about {format_bytes(available)} "
            f"is available; {hint}"
        )


def check_disk(needs: Mapping[PathLike, float], hint: str) -> None:
    """:class:`~sdprior.errors.OutputError` when the files ``needs`` maps to their estimated sizes (bytes)
    do not fit in the free space of their file systems (files on one file system are added up)."""
    by_device: dict[int, list[tuple[Path, float]]] = {}
    for path, size in needs.items():
        probe = Path(path)
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        by_device.setdefault(probe.stat().st_dev, []).append((Path(path), float(size)))
    for files in by_device.values():
        need = sum(size for _, size in files)
        free = free_disk_bytes(files[0][0])
        if need > free:
            listed = ", ".join(f"{path} {format_bytes(size)}" for path, size in files)
            raise OutputError(
                f"the outputs need about {format_bytes(need)} of disk ({listed}) but "
                f"{format_bytes(free)} is free there; {hint}"
            )
