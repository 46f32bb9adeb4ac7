"""Resource guards of a cache build: sample count, disk and memory, estimated before anything is written.

A job over a limit is refused with :class:`~sdprior.errors.ConfigError`, the estimate in its message
and the parameter that lifts the limit (``max_samples``, ``max_disk_gb``, ``max_memory_gb``), so a user
who means it can go on.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from ..errors import ConfigError
from ..grid import positive_float, positive_int

#: planned samples above this are refused unless ``max_samples`` is raised (4 million poses of
#: ``lane_spacing_m=0.001`` filled 69 GB; nuScenes trainval has 34,149 samples)
DEFAULT_MAX_SAMPLES = 1_000_000

#: the disk estimate is grown by this factor (npy headers, records, filesystem blocks) ...
DISK_MARGIN = 1.05
#: ... and this much is left free on the filesystem
DISK_RESERVE_BYTES = 256 << 20

#: memory of one chunk being drawn, relative to its stored bytes (render + encode + serialise copies)
MEMORY_FACTOR = 3.0


def format_bytes(n: float) -> str:
    """``69_300_000_000`` -> ``"69.3 GB"`` (decimal units)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError  # pragma: no cover


def check_sample_count(n_samples: int, max_samples: int | None, what: str = "the job") -> None:
    """ConfigError when ``n_samples`` exceeds ``max_samples`` (``None``: no limit)."""
    if max_samples is None:
        return
    max_samples = positive_int("max_samples", max_samples)
    if n_samples > max_samples:
        raise ConfigError(
            f"{what} plans {n_samples:,} samples, more than max_samples {max_samples:,}: use fewer or sparser "
            "samples, or raise max_samples if you mean it"
        )


def _existing_ancestor(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_disk(target: Path, needed_bytes: int, detail: str, max_disk_gb: float | None) -> None:
    """ConfigError when writing ``needed_bytes`` under ``target`` would not fit: over ``max_disk_gb``
    when given, else over the free space of ``target``'s filesystem less a margin. ``detail`` says how
    the estimate was made (e.g. ``"4,000,000 samples x 17.3 kB"``)."""
    need = needed_bytes * DISK_MARGIN
    if max_disk_gb is not None:
        limit = positive_float("max_disk_gb", max_disk_gb) * 1e9
        if need > limit:
            raise ConfigError(
                f"this cache needs about {format_bytes(need)} of disk ({detail}), more than max_disk_gb "
                f"{max_disk_gb:g}: use fewer samples, a smaller range or a coarser resolution, or raise max_disk_gb"
            )
        return
    where = _existing_ancestor(target)
    free = shutil.disk_usage(where).free
    if need + DISK_RESERVE_BYTES > free:
        raise ConfigError(
            f"this cache needs about {format_bytes(need)} of disk ({detail}) but {where} has "
            f"{format_bytes(free)} free: free space, use fewer samples, a smaller range or a coarser resolution, "
            "or set max_disk_gb if you mean it"
        )


def available_memory() -> int | None:
    """Bytes of memory available to a new job (``MemAvailable`` of /proc/meminfo), ``None`` if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(needed_bytes: int, detail: str, max_memory_gb: float | None) -> None:
    """ConfigError when ``needed_bytes`` exceed ``max_memory_gb`` (when given) or the available memory."""
    if max_memory_gb is not None:
        limit: float | None = positive_float("max_memory_gb", max_memory_gb) * 1e9
        over = f"more than max_memory_gb {max_memory_gb:g}"
    else:
        limit = available_memory()
        over = f"but {format_bytes(limit or 0)} is available"
    if limit is not None and needed_bytes > limit:
        raise ConfigError(
            f"drawing this cache needs about {format_bytes(needed_bytes)} of memory ({detail}), {over}: "
            "use a smaller chunk_size or fewer workers (or a smaller range or a coarser resolution), "
            "or set max_memory_gb if you mean it"
        )
