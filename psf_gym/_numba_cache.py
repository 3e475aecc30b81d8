"""A cross-process lock around numba's on-disk cache saves.

numba's ``IndexDataCacheFile.save`` reads a function's cache index, adds the new overload,
picks the first free data-file name and writes the index back, with no lock. Two processes
that compile overloads of one function at the same time can therefore both read the old
index and both take the same data-file name: the index that is written last loses the other
process's entry (a later process compiles that overload again, seconds in its first steps),
and it may name the data file the other process wrote for a different overload
(numba/numba#4807, crashes from parallel cache generation; numba/numba#10128, where numba's
developers propose a file lock). psf-gym's warm-up (:mod:`psf_gym.warmup`) compiles
overlapping kernels in two processes side by side, and pytest-xdist's workers compile what it
left out: both install :func:`serialize_cache_saves`.

The lock is ``fcntl.flock`` on one file per user in the temporary directory, held for the
save only (loads stay lock-free: numba writes every file to a temporary name and renames it
into place). Saves are rare (one per compiled overload), so one lock for all functions costs
nothing measurable.
"""

from __future__ import annotations

import os
import tempfile

try:
    import fcntl
except ImportError:  # (not on Windows: the saves stay unserialized there)
    fcntl = None


def lock_path() -> str:
    """The lock file's path (one per user, in the temporary directory)."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return os.path.join(tempfile.gettempdir(), f"psf-gym-numba-cache-{uid}.lock")


def serialize_cache_saves() -> bool:
    """Make numba's cache saves in this process exclusive across processes (idempotent).

    Returns:
        Whether the lock is in place: False where ``fcntl`` is missing or numba's cache class
        has no ``save`` method to wrap (another numba layout: saves then run as before).
    """
    from numba.core import caching

    cls = getattr(caching, "IndexDataCacheFile", None)
    real = getattr(cls, "save", None)
    if getattr(real, "_psf_gym_locked", False):
        return True
    if fcntl is None or real is None:
        return False

    def save(self, key, data):
        try:
            fh = open(lock_path(), "a")  # noqa: SIM115 (closed below, on every path)
        except OSError:  # (no writable temporary directory: save as numba does)
            real(self, key, data)
            return
        with fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                real(self, key, data)
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    save.__wrapped__ = real
    save._psf_gym_locked = True
    cls.save = save
    return True
