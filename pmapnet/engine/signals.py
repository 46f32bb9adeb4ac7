"""Stopping a training cleanly: SIGINT (Ctrl-C) and SIGTERM (what Slurm, Kubernetes and ``timeout``
send) ask the loop to stop after the current step, which it checkpoints first (:class:`StopRequests`).
A second Ctrl-C stops at once (``KeyboardInterrupt``), as a user who insists expects."""

from __future__ import annotations

import signal
import threading
from types import FrameType, TracebackType
from typing import Any


class StopRequests:
    """While active (``with``), SIGINT and SIGTERM set :attr:`signal_name` instead of killing the process.
    Only the main thread can install handlers; elsewhere this is a no-op."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signal_name is not None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGINT and self.signal_name == "SIGINT":
            raise KeyboardInterrupt  # the second Ctrl-C
        self.signal_name = signal.Signals(signum).name

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, traceback: TracebackType | None
    ) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
