"""Memory budgets: what a piece of work will need, checked against what the machine has *before* it starts.

A fit's memory grows linearly in its data points (measured with ``bench/fit.py --points``: about
:data:`BYTES_PER_POINT` bytes a point in float64 on top of the model's own, from the per-point projection
state, basis values and the autograd graph of the data term). Past what the machine can give, the fit is
refused up front with the numbers and what to do (``scan.max_points`` or ``scan.voxel_size`` in a run
config, ``--max-points`` on ``fit-surface``) instead of being killed by the OOM killer minutes later.
:func:`pooled_memory` keeps the heap a fit frees for its next evaluation (glibc only).

Standard library only (the math core may import it).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
from collections.abc import Iterator

from .errors import FacemorphError, ResourceError  # ResourceError re-exported: it lived here

__all__ = ["ResourceError", "BYTES_PER_POINT", "available_memory", "check_memory", "fit_memory", "mesh_memory",
           "human", "pooled_memory"]

#: Peak bytes a data point costs a float64 fit (measured 6.4 KB on the shell at 2·10⁵ points; rounded up).
BYTES_PER_POINT = 8_000
#: Bytes a mesh element costs to build and write (nodal parameters, element maps, the EX text): generous.
BYTES_PER_ELEMENT = 40_000
#: The share of the available memory one piece of work may plan to use.
USABLE_SHARE = 0.9


def human(n: float) -> str:
    """Bytes as ``1.2 GB``."""
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} PB"


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_available() -> int | None:
    """What the cgroup (v2 or v1) limit still allows, where there is one."""
    for limit_path, usage_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_path, encoding="ascii") as fh:
                text = fh.read().strip()
            if text == "max":
                return None
            limit = int(text)
            if limit >= 1 << 60:  # v1's "no limit"
                return None
            with open(usage_path, encoding="ascii") as fh:
                usage = int(fh.read().strip())
            return max(limit - usage, 0)
        except (OSError, ValueError):
            continue
    return None


def available_memory() -> int | None:
    """Bytes this process may still allocate (the smaller of the kernel's MemAvailable and a cgroup limit's
    headroom); ``FACEMORPH_MEMORY`` (bytes) overrides it. None where it cannot be told (not Linux)."""
    env = os.environ.get("FACEMORPH_MEMORY")
    if env:
        try:
            return int(float(env))
        except ValueError:
            raise FacemorphError(f"FACEMORPH_MEMORY must be a number of bytes, got {env!r}") from None
    known = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    return min(known) if known else None


def check_memory(need: float, what: str, hint: str) -> None:
    """Raise :class:`ResourceError` when ``need`` bytes exceed :data:`USABLE_SHARE` of the available memory.

    ``what`` names the work (``"fit of 10000000 points"``), ``hint`` says what to do instead.
    """
    avail = available_memory()
    if avail is None or need <= USABLE_SHARE * avail:
        return
    raise ResourceError(f"{what} needs about {human(need)} of memory, but this machine has {human(avail)} available: "
                        f"{hint}")


def fit_memory(n_points: int, dtype_bytes: int = 8) -> float:
    """Bytes the data points of a fit need at its peak (:data:`BYTES_PER_POINT`, scaled to the dtype)."""
    return float(n_points) * BYTES_PER_POINT * dtype_bytes / 8.0


def mesh_memory(n_elements: float) -> float:
    """Bytes building and writing a mesh of ``n_elements`` elements needs (:data:`BYTES_PER_ELEMENT` each)."""
    return float(n_elements) * BYTES_PER_ELEMENT


# ---------------------------------------------------------------------------------------------- the heap
#: glibc's mallopt parameters, and their defaults (glibc 2.x: 128 KiB each, the mmap threshold then rising
#: with the blocks freed).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_GLIBC_DEFAULT = 128 * 1024
#: In :func:`pooled_memory`: blocks up to 32 MiB (glibc's largest mmap threshold on 64-bit) come from the
#: heap, and up to 1 GiB of freed heap is kept for reuse.
POOL_MMAP_THRESHOLD = 32 * 1024 * 1024
POOL_TRIM_THRESHOLD = 1 << 30
_MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")
_pool_lock = threading.Lock()
_pool_depth = 0


def _glibc():
    """The process's glibc (for ``mallopt``), or None (another C library, or not Linux)."""
    try:
        libc = ctypes.CDLL(None)  # the process's own symbols (a TypeError on Windows)
        libc.gnu_get_libc_version  # noqa: B018  (only glibc has it)
        return libc
    except (OSError, AttributeError, TypeError):
        return None


@contextlib.contextmanager
def pooled_memory() -> Iterator[bool]:
    """Keep freed memory in the process for reuse while the block runs; yields whether it could.

    A fit allocates and frees the same few-megabyte tensors at every evaluation. glibc's malloc serves
    blocks above its mmap threshold (128 KiB at first) with fresh pages from the kernel and hands them back
    on free, so each of those tensors costs a page fault per 4 KiB and the zeroing of its pages: the
    real-scan fit took 420,000 faults and 1.1 s of system time without it on the 2-core reference machine,
    and 90,000 and 0.25 s with it (``docs/benchmarks.md``).
    Inside the block blocks up to :data:`POOL_MMAP_THRESHOLD` come from the heap and up to
    :data:`POOL_TRIM_THRESHOLD` of freed heap is kept; after the outermost block both thresholds are
    glibc's defaults again (fixed, no longer adapted) and the kept memory is trimmed back to the kernel.
    Nothing changes where the C library is not glibc, where ``MALLOC_*_`` variables set the allocator
    already, or with ``FACEMORPH_POOLED_MEMORY=0``. Nested and concurrent blocks share one setting.
    """
    global _pool_depth
    libc = None
    if os.environ.get("FACEMORPH_POOLED_MEMORY", "1") != "0" and not any(v in os.environ for v in _MALLOC_ENV):
        libc = _glibc()
    if libc is None:
        yield False
        return
    with _pool_lock:
        if _pool_depth == 0:
            libc.mallopt(_M_MMAP_THRESHOLD, POOL_MMAP_THRESHOLD)
            libc.mallopt(_M_TRIM_THRESHOLD, POOL_TRIM_THRESHOLD)
        _pool_depth += 1
    try:
        yield True
    finally:
        with _pool_lock:
            _pool_depth -= 1
            if _pool_depth == 0:
                libc.mallopt(_M_TRIM_THRESHOLD, _GLIBC_DEFAULT)
                libc.mallopt(_M_MMAP_THRESHOLD, _GLIBC_DEFAULT)
                libc.malloc_trim(0)
