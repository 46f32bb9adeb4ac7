"""Worker processes for the vector AP protocols (``evaluate_vectors(..., workers=N)``, ``sdprior eval-vectors
--workers N``): independent pieces of one evaluation (P-MapNet's chunks of frames, MapTR's classes) scored
in other processes, their results returned in the pieces' order so that every sum is taken in the same
order as in one process (the same result, bit for bit).

The workers are spawned, not forked: a fork copies OpenCV's thread pool in whatever state it is (a
parent that has drawn or transformed with OpenCV leaves its workers deadlocked), and spawning works on
every platform. Each worker reads the evaluation's arrays once, from a temporary pickle, and runs
OpenCV on one thread: one worker is one process on one core. Starting a worker costs about a second
(importing numpy, OpenCV and shapely), so workers pay off on evaluations of thousands of samples.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")

#: in a worker: the function and arguments of the evaluation's pieces (set by :func:`_start`)
_JOB: tuple[Callable[..., Any], tuple[Any, ...]] | None = None


def _start(path: str) -> None:
    global _JOB
    import cv2

    cv2.setNumThreads(1)
    with open(path, "rb") as f:
        _JOB = pickle.load(f)


def _piece(index: Any) -> Any:
    assert _JOB is not None  # set by the pool's initializer
    func, args = _JOB
    return func(*args, index)


def map_pieces(func: Callable[..., T], args: tuple[Any, ...], pieces: Sequence[Any], workers: int) -> Iterator[T]:
    """``func(*args, piece)`` for each of ``pieces``, in order: in ``workers`` spawned processes when there
    are more than one worker and more than one piece, else in this process. ``func`` must be a module-level
    function and ``args`` picklable."""
    workers = min(int(workers), len(pieces))
    if workers <= 1:
        for piece in pieces:
            yield func(*args, piece)
        return
    context = multiprocessing.get_context("spawn")
    # the job goes through a file that every worker reads as it starts: handed to the pool as an argument it
    # would be piped to one worker after the other, each pipe waiting for its worker's imports
    with tempfile.TemporaryDirectory(prefix="sdprior-eval-") as tmp:
        path = os.path.join(tmp, "job.pickle")
        with open(path, "wb") as f:
            pickle.dump((func, args), f, protocol=pickle.HIGHEST_PROTOCOL)
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_start, initargs=(path,)) as pool:
            yield from pool.map(_piece, pieces)
