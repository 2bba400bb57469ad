"""Thread counts for a computation: torch's intra-op threads and the BLAS pools (OpenBLAS, MKL) that scipy and
numpy use, set for its duration and restored after.

A fit is many small kernels: on a machine with other load, more threads than free cores make each of them
wait for the others (on the 2-core reference machine torch's default of 2 threads made a real-scan run 9×
slower than 1). ``"auto"`` therefore uses one thread unless the problem is large enough for the dense
factorizations to pay for more, and never more than the cores the load leaves free. The crossover is
measured by ``bench/fit.py --threads`` (``docs/benchmarks.md``).

This module imports torch only (threadpoolctl and scipy, when installed, inside the functions that use them).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

from .errors import FacemorphError

__all__ = ["resolve", "limited", "AUTO_MIN_UNKNOWNS"]

#: ``"auto"`` uses more than one thread only from this many free unknowns on (3 per free parameter row).
AUTO_MIN_UNKNOWNS = 20000


def _free_cores() -> int:
    n = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - not on Linux/macOS
        load = 0.0
    return max(1, min(n, int(n - load + 0.5)))


def resolve(setting: int | str | None, unknowns: int | None = None) -> int | None:
    """The thread count for ``setting``: an int ≥ 1 as it is; ``"auto"``: 1 below
    :data:`AUTO_MIN_UNKNOWNS` free unknowns (or when ``unknowns`` is unknown), else the cores the current
    load leaves free; ``None``: leave the current settings alone (returns None).

    Raises:
        FacemorphError: a count below 1 or an unknown word.
    """
    if setting is None:
        return None
    if isinstance(setting, str):
        if setting.strip().lower() != "auto":
            try:
                setting = int(setting)
            except ValueError:
                raise FacemorphError(f"threads must be a number >= 1 or 'auto', got {setting!r}") from None
        else:
            if unknowns is None or unknowns < AUTO_MIN_UNKNOWNS:
                return 1
            return _free_cores()
    if isinstance(setting, bool) or not isinstance(setting, int) or setting < 1:
        raise FacemorphError(f"threads must be a number >= 1 or 'auto', got {setting!r}")
    return int(setting)


@contextlib.contextmanager
def limited(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads and BLAS threads (``None``: change nothing)."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    pool = None
    try:
        # threadpoolctl limits only the BLAS libraries already loaded: scipy's is loaded first, else the first
        # fit of a process (the CLI's) would factor with all of OpenBLAS's threads, and end elsewhere in the
        # last digits than the same fit run again.
        import scipy.linalg  # noqa: F401
    except ImportError:  # pragma: no cover - scipy is a dependency
        pass
    try:
        from threadpoolctl import threadpool_limits

        pool = threadpool_limits(limits=n)
    except ImportError:  # pragma: no cover - threadpoolctl is a dependency
        pool = None
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
        if pool is not None:
            pool.restore_original_limits()
