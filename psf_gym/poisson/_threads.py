"""Thread count used by the numba Poisson kernels: all cores on an idle machine, else one.

numba's OpenMP parallel regions end in a barrier that waits for the slowest thread, so when
the cores are oversubscribed every region can cost a scheduler time slice. Measured on the
2-core machine (100^3 cold solve, split-layout multigrid): idle 1 thread 94 ms / 2 threads
53 ms; next to one busy process 200 / 117 ms (2 still win); next to four busy processes
292 / 566 ms median (2 lose, with a large spread). The default mode ``"auto"`` therefore reads
the instantaneous number of runnable tasks from ``/proc/loadavg`` (~20 us) before each solve
and again before each multigrid cycle (:func:`refresh`), and uses every core only while that
count (this process included) does not exceed the core count *and* the 1-minute load average
is at most ``cores - 0.5`` (bursty neighbours idle at that instant still stall later barriers:
with the count alone, a benchmark next to an intermittent 2-thread job had a median of 328 ms
against 95 ms on 1 thread). With two other busy tasks on the 2 cores, 2 threads made the cold
solve 13x slower (1300 ms vs 100 ms on 1 thread).

The 1-minute load average counts this process too: a process that keeps both cores busy (a
training loop, a benchmark) drives it to ~2 within a minute and would then lock itself out of
its second core. :func:`own_load` therefore keeps the process's own CPU use (cores, from
``time.process_time``) as an average with the kernel's time constant (``exp(-Δt / 60 s)``),
and the test above becomes one on the load of the *other* tasks: all cores while
``recent - own_load() <= cores - 1.5`` (on 2 cores: others below half a core; the former
``recent <= cores - 0.5`` meant the same for a process that used about one core itself, and two
pytest-xdist workers still see each other and keep to one thread each).
(Before this correction ``benchmarks/bench_wrapper.py --steps 400`` crossed the threshold with
its own load about a minute into its run, so its last rows ran on one thread.) Contention
below the operating system is invisible here: on this shared 2-core VM, 2 threads ran the
100^3 cold solve 1.46x faster than 1 early in session 7 (57 against 84 ms), an hour later a
pure compute loop only 1.2x faster, and then the moving scene's warm solve was 1.06x faster on
1 thread.

The 1-minute average remembers a neighbour for a minute after it stopped: right after a
benchmark process exited, a new one ran the moving scene's steps on one thread at 15.1 ms
against 10.0 ms on two (the machine idle by then; session 14). Once a short history exists,
the test therefore uses :func:`others_load` instead: the CPU time of every other process,
from ``/proc/stat``'s busy ticks minus this process's own CPU time, averaged with time
constant :data:`OTHERS_TAU` (10 s: still longer than a bursty neighbour's on-off cycle, and
a neighbour that starts shows at once in the runnable count). Until the first
:data:`OTHERS_WINDOW` has passed, and where ``/proc/stat`` cannot be read, the 1-minute rule
above decides.
``PSF_POISSON_THREADS`` (an int, or ``auto``) or :func:`set_threads` override it.
"""

from __future__ import annotations

import math
import os
import time
from contextlib import contextmanager

import numba

from psf_gym.errors import InvalidParameterError

AUTO = "auto"


def _parse(value: str) -> int | str:
    value = (value or AUTO).strip().lower()
    if value == AUTO:
        return AUTO
    try:
        return max(1, int(value))
    except ValueError:
        return AUTO


_mode: int | str = _parse(os.environ.get("PSF_POISSON_THREADS", AUTO))
LOAD_TAU = 60.0
"""Time constant [s] of the kernel's 1-minute load average (and of :func:`own_load`)."""
_own = {"wall": None, "cpu": 0.0, "avg": 0.0}
RECHECK_S = 0.005
"""An ``"auto"`` count is reused for this long [s] before ``/proc/loadavg`` is read again: a
moving-scene step resolves it about ten times in ~10 ms (each solve, cycle and field pass),
~20 us each, while a cycle's damage under new contention is bounded just as well by a
re-read every few milliseconds."""
_resolved = {"at": -math.inf, "n": 1}
OTHERS_TAU = 10.0
"""Time constant [s] of :func:`others_load`."""
OTHERS_WINDOW = 0.25
"""Shortest interval [s] folded into :func:`others_load` (``/proc/stat`` counts 10 ms ticks:
over 0.25 s a tick of error is 0.04 cores)."""
_others: dict = {"wall": None, "busy": 0.0, "cpu": 0.0, "avg": None}
_TICK = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0


def set_threads(n: int | str) -> None:
    """Set the numba thread count of later solves: an int in [1, NUMBA_NUM_THREADS] or "auto"."""
    global _mode
    _resolved["at"] = -math.inf
    if n == AUTO:
        _mode = AUTO
        return
    cap = numba.config.NUMBA_NUM_THREADS
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= cap:
        raise InvalidParameterError(
            f"threads must be 'auto' or an int in [1, {cap}], "
            f"got {n!r}"
        )
    _mode = n


def thread_mode() -> int | str:
    """The configured mode: a fixed int or ``"auto"``."""
    return _mode


def _load() -> tuple[float, int]:
    # /proc/loadavg: "1-min 5-min 15-min runnable/total last-pid" (runnable includes us).
    try:
        with open("/proc/loadavg") as fh:
            f = fh.read().split()
        return float(f[0]), int(f[3].split("/")[0])
    except (OSError, ValueError, IndexError):
        return float("inf"), 1 << 30  # unknown: behave as on a loaded machine



def _busy() -> float | None:
    # /proc/stat's first line: "cpu user nice system idle iowait irq softirq steal ..." in
    # ticks of all cores since boot; busy = all but idle, iowait and steal (another VM's).
    try:
        with open("/proc/stat") as fh:
            f = fh.readline().split()
        user, nice, system, _idle, _iowait, irq, softirq = (int(v) for v in f[1:8])
        return (user + nice + system + irq + softirq) / _TICK
    except (OSError, ValueError):
        return None


def others_load() -> float | None:
    """CPU use [cores] of all other processes, averaged over the last ~:data:`OTHERS_TAU` s.

    Each call at least :data:`OTHERS_WINDOW` after the previous sample folds the machine's
    busy CPU time since then (``/proc/stat``) minus this process's (``time.process_time``)
    into an exponential average; the first interval starts it.

    Returns:
        The average, or None before the first interval has passed or when ``/proc/stat``
        cannot be read.
    """
    wall = time.monotonic()
    prev = _others["wall"]
    if prev is not None and wall - prev < OTHERS_WINDOW:
        return _others["avg"]  # (no file read: /proc/stat costs ~30 us)
    cpu, busy = time.process_time(), _busy()
    if busy is None:
        return None
    if prev is None:
        _others.update(wall=wall, busy=busy, cpu=cpu)
        return None
    dt = wall - prev  # (>= OTHERS_WINDOW here)
    # (Ticks and the process clock are sampled apart: clamp the small negative rates.)
    rate = max(0.0, (busy - _others["busy"] - (cpu - _others["cpu"])) / dt)
    avg = _others["avg"]
    decay = math.exp(-dt / OTHERS_TAU)
    _others["avg"] = rate if avg is None else avg * decay + rate * (1.0 - decay)
    _others.update(wall=wall, busy=busy, cpu=cpu)
    return _others["avg"]


def own_load() -> float:
    """This process's CPU use [cores], averaged like the 1-minute load average.

    Each call folds the CPU time used since the previous call (all threads, user + system)
    into an exponential average with time constant :data:`LOAD_TAU`, the way the kernel
    folds its runnable count; the first call starts it at 0 (nothing is known yet).
    """
    wall, cpu = time.monotonic(), time.process_time()
    prev = _own["wall"]
    if prev is not None and wall > prev:
        dt = wall - prev
        decay = math.exp(-dt / LOAD_TAU)
        rate = (cpu - _own["cpu"]) / dt
        _own["avg"] = _own["avg"] * decay + rate * (1.0 - decay)
    if prev is None or wall > prev:
        _own["wall"], _own["cpu"] = wall, cpu
    return _own["avg"]


def get_threads() -> int:
    """Thread count the kernels use now (``"auto"`` resolved against the current load)."""
    cap = numba.config.NUMBA_NUM_THREADS
    if _mode != AUTO:
        return min(int(_mode), cap)
    at = time.monotonic()
    if at - _resolved["at"] < RECHECK_S:
        return min(_resolved["n"], cap)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cores = min(cores or 1, cap)
    recent, now = _load()
    # Both: nothing else runnable right now and the recent past mostly idle apart from this
    # process (bursty neighbours idle at this instant would still stall the next barriers).
    others = others_load()
    if others is None:  # no short history yet: the 1-minute load average, less our own
        others = recent - own_load()
    n = cores if now <= cores and others <= cores - 1.5 else 1
    _resolved["at"], _resolved["n"] = at, n
    return n


def refresh() -> None:
    """Re-resolve ``"auto"`` now (between kernels of a running solve; ~20 us).

    A solve spans dozens of parallel regions; when other work starts mid-solve, dropping to
    one thread at the next cycle bounds the damage (measured: 2 threads next to two busy
    tasks ran a 55 ms cold solve in ~1300 ms, 1 thread in ~100 ms).
    """
    if _mode == AUTO:
        n = get_threads()
        if n != numba.get_num_threads():  # (setting it costs ~6 us even when unchanged)
            numba.set_num_threads(n)


@contextmanager
def kernel_threads():
    """Run the enclosed kernels with :func:`get_threads` numba threads (restored on exit)."""
    prev, n = numba.get_num_threads(), get_threads()
    if n == prev:
        yield
        return
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(prev)
