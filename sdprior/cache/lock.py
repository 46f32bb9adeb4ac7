"""Who may write a cache directory: POSIX record locks on ``<cache>/.lock``.

One lock file, three kinds of byte-range lock (``fcntl.lockf``; the kernel drops them when the process
exits or is killed, so a crashed build never blocks the next one):

- byte 0, exclusive, held briefly: the *manifest* lock. Whoever holds it checks the manifest against its
  own configuration and writes the manifest and index of a new cache; a writer of another
  configuration finds the manifest there and fails at once, without touching a chunk.
- byte 1, shared, held for the whole build: the *in-use* lock. While any writer holds it nobody deletes
  the lock file (see :meth:`CacheLock.close`).
- byte ``2 + c``, exclusive, held while chunk ``c`` is checked or built: the *chunk* lock. Writers of
  the same configuration (a second run of the same command, or shards ``i/n`` of a cluster job) share
  the work chunk by chunk; a chunk another writer holds is skipped and, at the end, waited for.

The last writer out (the one that can lock the whole file) removes the temporaries killed builds left
and deletes the lock file, so a finished cache holds nothing hidden. Locks are per process: threads of
one process are not kept apart. Where the filesystem has no locks (``ENOLCK``, ``EOPNOTSUPP``), the build
goes on unlocked with a warning.
"""

from __future__ import annotations

import errno
import os
import warnings
from pathlib import Path
from types import TracebackType

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".lock"
_MANIFEST, _IN_USE, _FIRST_CHUNK = 0, 1, 2
_UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


class CacheLock:
    """The locks of one writer process on one cache directory (open it with :meth:`acquire`)."""

    def __init__(self, root: Path, fd: int | None) -> None:
        self.root = root
        self._fd = fd

    @classmethod
    def acquire(cls, root: str | os.PathLike[str]) -> CacheLock:
        """Open (creating ``root`` and the lock file as needed) and take the in-use lock, holding the
        manifest lock too until :meth:`release_manifest`."""
        root = Path(root)
        if fcntl is None:  # pragma: no cover
            root.mkdir(parents=True, exist_ok=True)
            return cls(root, None)
        path = root / LOCK_NAME
        while True:
            root.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX, 1, _MANIFEST)
            except OSError as exc:
                os.close(fd)
                if exc.errno in _UNSUPPORTED:
                    warnings.warn(
                        f"{root}: this filesystem has no file locks; do not run two builds into this cache at once",
                        stacklevel=2,
                    )
                    return cls(root, None)
                raise
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file the last writer out deleted meanwhile
                fcntl.lockf(fd, fcntl.LOCK_SH, 1, _IN_USE)
                return cls(root, fd)
            os.close(fd)

    @classmethod
    def attach(cls, root: str | os.PathLike[str], locked: bool = True) -> CacheLock:
        """The chunk locks of a worker process of a writer that holds the in-use lock (so the lock
        file cannot go away meanwhile); ``locked=False``: a writer without locks."""
        root = Path(root)
        if fcntl is None or not locked:
            return cls(root, None)
        fd = os.open(root / LOCK_NAME, os.O_RDWR)
        fcntl.lockf(fd, fcntl.LOCK_SH, 1, _IN_USE)
        return cls(root, fd)

    @property
    def locked(self) -> bool:
        """Whether this writer holds real locks (False where the filesystem has none)."""
        return self._fd is not None

    def release_manifest(self) -> None:
        """Let other writers read the manifest (after checking or writing it)."""
        if self._fd is not None:
            fcntl.lockf(self._fd, fcntl.LOCK_UN, 1, _MANIFEST)

    def try_chunk(self, chunk: int) -> bool:
        """Take chunk ``chunk``'s lock if no other writer holds it; True when taken."""
        if self._fd is None:
            return True
        try:
            fcntl.lockf(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, _FIRST_CHUNK + chunk)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                return False
            raise
        return True

    def wait_chunk(self, chunk: int) -> None:
        """Take chunk ``chunk``'s lock, waiting for the writer that holds it."""
        if self._fd is not None:
            fcntl.lockf(self._fd, fcntl.LOCK_EX, 1, _FIRST_CHUNK + chunk)

    def release_chunk(self, chunk: int) -> None:
        if self._fd is not None:
            fcntl.lockf(self._fd, fcntl.LOCK_UN, 1, _FIRST_CHUNK + chunk)

    def close(self) -> bool:
        """Give every lock up. When no other writer holds any, first remove what killed builds left
        (hidden temporaries of the directory and of ``chunks/``) and the lock file itself; True then."""
        fd, self._fd = self._fd, None
        if fd is None:
            return False
        last = False
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 0, 0)  # the whole file: nobody else is here
            last = True
        except OSError:
            pass
        try:
            if last:
                remove_temporaries(self.root)
                remove_temporaries(self.root / "chunks")
                (self.root / LOCK_NAME).unlink(missing_ok=True)
        finally:
            os.close(fd)  # drops this process's locks
        return last

    def __enter__(self) -> CacheLock:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()


def remove_temporaries(directory: Path, chunks: set[int] | None = None) -> int:
    """Delete the hidden temporaries (``.name.XXXX.tmp``) in ``directory``, or only those of ``chunks``
    when given (whose locks the caller holds). Never the lock file. Returns how many were removed."""
    wanted = None if chunks is None else {f"{c:05d}" for c in chunks}
    try:
        entries = list(directory.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return 0
    removed = 0
    for entry in entries:
        if not entry.name.startswith(".") or entry.name == LOCK_NAME:
            continue
        if wanted is not None:
            stem = entry.name[1:].split(".", 1)[0]  # ".sd-00012.npy.abc123.tmp" -> "sd-00012"
            if stem.rsplit("-", 1)[-1] not in wanted:
                continue
        try:
            entry.unlink()
            removed += 1
        except (FileNotFoundError, IsADirectoryError, PermissionError):
            pass
    return removed
