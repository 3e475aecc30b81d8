"""numba's cache saves under the cross-process lock of psf_gym._numba_cache."""

from __future__ import annotations

import multiprocessing as mp
import subprocess
import sys

from numba.core import caching

from psf_gym import _numba_cache

SAVES = 40


def _save_many(path: str, start: int, lock: bool, barrier) -> None:
    if lock:
        _numba_cache.serialize_cache_saves()
    else:  # (this test process installed the lock in conftest: numba's own save here)
        save = caching.IndexDataCacheFile.save
        caching.IndexDataCacheFile.save = getattr(save, "__wrapped__", save)
    cache = caching.IndexDataCacheFile(path, "f", "stamp")
    barrier.wait()
    for i in range(start, start + SAVES):
        cache.save(("sig", i), ("payload", i))


def _race(tmp_path, lock: bool) -> dict:
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_save_many, args=(str(tmp_path), s, lock, barrier))
             for s in (0, 1000)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    cache = caching.IndexDataCacheFile(str(tmp_path), "f", "stamp")
    keys = [("sig", i) for s in (0, 1000) for i in range(s, s + SAVES)]
    return {k: cache.load(k) for k in keys}


def test_locked_saves_from_two_processes_keep_every_overload(tmp_path):
    loaded = _race(tmp_path, lock=True)
    # Every overload is in the index, and its data file holds its own payload.
    assert all(v == ("payload", k[1]) for k, v in loaded.items())


def test_unlocked_saves_from_two_processes_lose_overloads(tmp_path):
    # numba's own save races (numba/numba#4807): the locked test above can fail (here ~40
    # of the 80 overloads were lost or pointed at the other process's data, every run).
    loaded = _race(tmp_path, lock=False)
    assert sum(v != ("payload", k[1]) for k, v in loaded.items()) > 0


def test_install_is_idempotent_and_wraps_numbas_save():
    assert _numba_cache.serialize_cache_saves() and _numba_cache.serialize_cache_saves()
    assert caching.IndexDataCacheFile.save.__wrapped__ is not None
    assert _numba_cache.lock_path().endswith(".lock")


def test_make_env_locks_the_cache_saves_of_its_process():
    # (A process of its own: this one installed the lock in conftest.)
    code = ("from numba.core import caching\n"
            "from psf_gym.agents.make_env import make_env\n"
            "assert not hasattr(caching.IndexDataCacheFile.save, '__wrapped__')\n"
            "make_env('psf_gym/FR3ReachClutter-v0', filter='none', monitor=False).close()\n"
            "assert hasattr(caching.IndexDataCacheFile.save, '__wrapped__')\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_a_lock_file_that_cannot_be_opened_leaves_the_save_to_numba(tmp_path, monkeypatch):
    _numba_cache.serialize_cache_saves()
    monkeypatch.setattr(_numba_cache, "lock_path", lambda: str(tmp_path / "missing" / "x.lock"))
    cache = caching.IndexDataCacheFile(str(tmp_path), "f", "stamp")
    cache.save(("sig", 1), ("payload", 1))
    assert cache.load(("sig", 1)) == ("payload", 1)
