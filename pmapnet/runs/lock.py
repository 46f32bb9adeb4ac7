"""Who may write a run directory: one training process at a time, by a POSIX lock on ``RUN_DIR/.lock``.

Two trainings into one directory at the same moment would leave one run's ``config.toml`` with the
other's ``checkpoint.pt``; the second one gets a one-line :class:`~pmapnet.errors.RunError` instead. The
kernel drops the lock when its process exits or is killed, so a crashed run never blocks the next one;
the lock file is removed when the run ends (a finished run holds nothing hidden). Under ``torchrun``
rank 0 holds it. Where the filesystem has no locks (``ENOLCK``...) the run goes on unlocked with a
warning. The temporaries a killed run left (``.checkpoint.pt.*`` and the like, see
:func:`sdprior.atomicio.atomic_path`) are removed when the lock is taken.
"""

from __future__ import annotations

import contextlib
import errno
import os
import warnings
from pathlib import Path

from ..errors import RunError
from .layout import LOCK_NAME, RUN_FILES, SNAPSHOTS

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

_UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


class RunLock:
    """The exclusive lock of one training process on a run directory (:meth:`acquire`, :meth:`release`)."""

    def __init__(self, run_dir: Path, fd: int | None) -> None:
        self.run_dir = run_dir
        self._fd = fd

    @classmethod
    def acquire(cls, run_dir: str | os.PathLike[str]) -> RunLock:
        """Create ``run_dir`` if needed and lock it; RunError (one line) when another process holds it."""
        run_dir = Path(run_dir)
        path = run_dir / LOCK_NAME
        while True:
            try:
                run_dir.mkdir(parents=True, exist_ok=True)
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as exc:
                raise RunError(f"cannot create run directory {run_dir}: {exc.strerror or exc}") from None
            if fcntl is None:  # pragma: no cover
                return cls(run_dir, fd)
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = _read_pid(fd)
                os.close(fd)
                if exc.errno in _UNSUPPORTED:
                    warnings.warn(
                        f"{run_dir}: this filesystem has no file locks; do not run two trainings into it at once",
                        stacklevel=2,
                    )
                    return cls(run_dir, None)
                if exc.errno in (errno.EAGAIN, errno.EACCES):
                    who = f" (process {holder})" if holder else ""
                    raise RunError(
                        f"run directory {run_dir} is in use by another pmapnet training{who}; wait for it to end, "
                        "or choose another output directory"
                    ) from None
                raise
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file that the previous holder deleted meanwhile
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                remove_temporaries(run_dir)
                return cls(run_dir, fd)
            os.close(fd)

    def release(self) -> None:
        """Remove the lock file (while still holding it) and release the lock."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            (self.run_dir / LOCK_NAME).unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None


def _read_pid(fd: int) -> str:
    try:
        return os.pread(fd, 32, 0).decode().strip()
    except (OSError, UnicodeDecodeError):
        return ""


def remove_temporaries(run_dir: Path) -> list[Path]:
    """Delete the atomic-write temporaries of the run's files that a killed process left; the deleted paths."""
    removed = []
    stales = [p for name in RUN_FILES for p in run_dir.glob(f".{name}.*")]
    stales += list((run_dir / SNAPSHOTS).glob(".epoch-*.pt.*"))  # the kept checkpoints' temporaries
    for stale in stales:
        with contextlib.suppress(OSError):
            stale.unlink()
            removed.append(stale)
    return removed
