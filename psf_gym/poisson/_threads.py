"""Thread count used by the numba Poisson kernels.

On a shared 2-core machine numba's parallel regions degrade catastrophically under load (every
``prange`` region waits for its slowest thread: with a load average of ~6, 2 threads made the
100^3 cold solve 13x *slower* than 1). The solver therefore runs its kernels on one thread by
default; set ``PSF_POISSON_THREADS`` (or :func:`set_threads`) to use more on a quiet machine.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import numba

from psf_gym.errors import InvalidParameterError

_threads = max(1, int(os.environ.get("PSF_POISSON_THREADS", "1") or 1))


def set_threads(n: int) -> None:
    """Set the numba thread count of later solves (1 <= n <= numba's NUMBA_NUM_THREADS)."""
    global _threads
    if not isinstance(n, int) or not 1 <= n <= numba.config.NUMBA_NUM_THREADS:
        raise InvalidParameterError(
            f"threads must be an int in [1, {numba.config.NUMBA_NUM_THREADS}], got {n!r}"
        )
    _threads = n


def get_threads() -> int:
    """Thread count the kernels use."""
    return min(_threads, numba.config.NUMBA_NUM_THREADS)


@contextmanager
def kernel_threads():
    """Run the enclosed kernels with :func:`get_threads` numba threads (restored on exit)."""
    prev = numba.get_num_threads()
    numba.set_num_threads(get_threads())
    try:
        yield
    finally:
        numba.set_num_threads(prev)
