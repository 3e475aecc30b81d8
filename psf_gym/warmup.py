"""Compile psf-gym's numba kernels ahead of first use, into numba's on-disk cache.

Every kernel is ``cache=True``, so it is compiled once per installation (into ``__pycache__``
next to its source) and loaded by every later process. On a fresh install that first
compilation takes minutes of one core: the first PSF solve, filter call or environment step
of a session stalls for it. ``python -m psf_gym.warmup`` does it up front, in two processes
that split the work between them:

* ``poisson``: cold and warm multigrid solves (serial and parallel kernels, the global warm
  update and the opt-in windowed one, a loose warm chain from the previous results, a
  sphere moving through a 100³ box: the coarse levels' float32 kernels and the hierarchy
  patch; its faces blocked 8 cells deep, as the wrapper's buffer blocks them, so that these
  solves also run cropped to the free cells' box);
* ``envs``: a few filtered steps of every environment in both control modes (robot
  kinematics, surface sampling, rasterization and buffering, the field and its bounds, the
  interior grading, the fused filter front, the escape search, true distances), with the
  Poisson solve replaced by a stand-in so that this process does not compile the solver's
  multigrid kernels a second time; then red-black SOR, array forcing and two alternating
  warm chains, which the ``poisson`` part would otherwise run last, so that the two
  processes end closer together (cold, on this 2-core machine: 148 and 127 s, against 183
  and 96 s before). The two then compile overloads of the same kernels at the same time, so
  each part's process serializes numba's cache saves (:mod:`psf_gym._numba_cache`):
  otherwise one's index write can drop the other's entry. Both solver parts run on every
  core (see :func:`_all_threads`).

The test suite runs it before its xdist workers start (``tests/conftest.py``), so that the two
workers do not both compile the same kernels.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Sequence
from contextlib import contextmanager

import numpy as np

from psf_gym._numba_cache import serialize_cache_saves

PARTS = ("poisson", "envs")


@contextmanager
def _all_threads():
    """Every core for the enclosed solves, whatever the load. The split finest level picks
    its relaxation kernel by the thread count (``sweep_par`` on several threads, else
    ``sweep_ser``; :class:`~psf_gym.poisson.split_level.SplitFine`): side by side with the
    other part, the ``"auto"`` rule would keep one thread, the parallel kernel would not be
    compiled, and a solve on an idle machine would compile it in its first steps (a 3 s
    reset, ``benchmarks/bench_first_steps.py``). The serial kernel's overloads are compiled
    all the same, by the levels below the parallel threshold (20³)."""
    import numba

    from psf_gym.poisson import _threads

    mode = _threads.thread_mode()
    _threads.set_threads(numba.config.NUMBA_NUM_THREADS)
    try:
        yield
    finally:
        _threads.set_threads(mode)


def warm_poisson() -> None:
    """Solve small PSF problems the ways the package's multigrid does (cold and warm)."""
    with _all_threads():
        _warm_poisson()


def _warm_poisson() -> None:
    from psf_gym import poisson
    from psf_gym.poisson import local

    default_windows = local.ENABLED
    for free, spacing in _random_problems():
        n = free.shape[0]
        ref = poisson.solve(free, spacing)
        moved = free.copy()
        moved[n // 2, n // 2, 1:n // 2] = False
        for tol, windows in ((1e-4, False), (3e-3, False), (3e-3, True)):
            # (The windowed update is opt-in, off by default; its tests switch it on.)
            local.ENABLED = windows
            try:
                poisson.solve(free, spacing, initial=ref.h)  # the cached mask: the previous one
                poisson.solve(moved, spacing, initial=ref.h, tol=tol)
            finally:
                local.ENABLED = default_windows
        # A loose warm chain from the results, as PSFPipeline runs it: the carried-over
        # iterate and its patched restriction (psf_gym.poisson._local_restrict).
        out = poisson.solve(free, spacing, initial=ref.h, tol=3e-3)
        for k in range(2, 4):
            step = free.copy()
            step[n // 2, n // 2, 1:n // k] = False
            out = poisson.solve(step, spacing, initial=out, tol=3e-3)
        # A read-only warm start, as a pipeline's field samples are (numba compiles read-only
        # arrays apart): loose and tight (SOR's: warm_poisson_side).
        frozen = out.h.copy()
        frozen.setflags(write=False)
        poisson.solve(moved, spacing, initial=frozen, tol=3e-3)
        poisson.solve(moved, spacing, initial=frozen, tol=1e-4)
    _warm_moving_sphere()


def _random_problems():
    """Random 20³ and 40³ free sets (40³ is above the parallel-kernel threshold, 32³ cells)."""
    rng = np.random.default_rng(0)
    for n in (20, 40):
        free = rng.random((n, n, n)) > 0.1
        free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = False
        yield free, 2.0 / n


def warm_poisson_side() -> None:
    """Red-black SOR (from zero and from a read-only warm start), array forcing and the
    alternating warm chains: the solver's warm-up that runs in the ``envs`` process, after
    its environments, where the multigrid kernels they share with :func:`warm_poisson` are
    by then mostly in the cache."""
    from psf_gym import poisson

    with _all_threads():
        for free, spacing in _random_problems():
            poisson.solve(free, spacing, method="sor", tol=1e-3)
            frozen = np.where(free, 0.01, 0.0)
            frozen.setflags(write=False)
            poisson.solve(free, spacing, initial=frozen, method="sor", tol=1e-3)
            poisson.solve(free, spacing, forcing=np.full(free.shape, -1.0))
            _warm_alternating(free.shape[0])


def _warm_alternating(n: int, steps: int = 4) -> None:
    """Two warm chains of a moving sphere, loose and tight, taking turns on one thread (as
    two pipelines of a ``DummyVecEnv`` do): neither continues from its own iterate, so each
    loads its warm start, a pipeline's read-only field samples with negative values on the
    blocked cells, and on these small grids the shell is too large for its cell cap."""
    from psf_gym import poisson

    c = (np.arange(n) + 0.5) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    chains: dict[float, np.ndarray | None] = {3e-3: None, 1e-4: None}
    for k in range(steps):
        free = (x - 0.5 - 0.01 * k) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.15 ** 2
        for tol, init in chains.items():
            h = poisson.solve(free, 1.0 / n, initial=init, tol=1e-6 if init is None else tol).h
            h[~free] = -0.01  # (the interior extension's sign)
            h.setflags(write=False)
            chains[tol] = h


def _warm_moving_sphere(n: int = 100, steps: int = 4) -> None:
    """Warm solves of a sphere moving by a cell per step in a box, as the moving scene runs
    them. The random masks above leave no coarse level below the first (a coarse cell is
    free only if its 8 children are), so the coarse kernels, their float32 overloads and the
    hierarchy patch compiled in the scene's first steps. At 100³ level 1 is above the
    parallel-kernel threshold and every coarse level keeps a free cell (a hierarchy that
    lost one is rebuilt, not patched). The faces are blocked 8 cells deep, as the wrapper's
    buffer blocks them: the solves run on the free cells' 84³ box (``poisson._crop``), and
    one warm start from an array takes the crop's copy-and-check path."""
    from psf_gym import poisson

    c = (np.arange(n) + 0.5) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    inner = np.zeros((n, n, n), dtype=bool)
    inner[8:-8, 8:-8, 8:-8] = True
    out = None
    for s in range(steps):
        free = inner & ((x - 0.3 - s / n) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.1 ** 2)
        out = poisson.solve(free, 2.0 / n, initial=out, tol=1e-6 if out is None else 3e-3)
    # A tight step (its shell on the float64 finest level), then a loose one from an array.
    free = inner & ((x - 0.3 - steps / n) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.1 ** 2)
    out = poisson.solve(free, 2.0 / n, initial=out, tol=1e-4)
    poisson.solve(free, 2.0 / n, initial=out.h.copy(), tol=3e-3)
    # A 3-cell jump: too many changed cells for the shell's row lists (breadth first).
    jump = inner & ((x - 0.3 - (steps + 3) / n) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2
                    > 0.1 ** 2)
    poisson.solve(jump, 2.0 / n, initial=out, tol=3e-3)


def _stand_in_solve(free, spacing, forcing=-1.0, initial=None, tol=1e-6, method="multigrid",
                    **_):
    from psf_gym.poisson.result import PoissonResult

    h = np.where(free, 0.05, 0.0)
    return PoissonResult(h, 0.0, 0, method, True, 0.0)


def warm_envs(steps: int = 3) -> None:
    """A few filtered steps of every environment, both control modes, with a stand-in solve."""
    import psf_gym.pipeline as pipeline
    from psf_gym.envs import ENV_IDS
    from psf_gym.safety_suite import run_episode

    pipeline.solve = _stand_in_solve  # (this process only: the "poisson" part compiles it)
    for env_id in ENV_IDS:
        for control in ("kinematic", "dynamic"):
            run_episode(env_id, "adversarial:ee_into_obstacle", filter_on=True, seed=0,
                        control=control, max_steps=steps)
        run_episode(env_id, "adversarial:random", filter_on=True, seed=0, max_steps=steps,
                    wrapper_kwargs={"occupancy": "depth"})
    _warm_escape(ENV_IDS[1])
    warm_poisson_side()


def _warm_escape(env_id: str) -> None:
    """The filter's escape search (line search, lift, certification), which a few steps rarely
    reach: it compiled at the first approaching obstacle without a certified QP answer, a ~2 s
    stall in the middle of an episode."""
    import gymnasium as gym

    from psf_gym.filter.escape import line_search
    from psf_gym.filter.reference import reference_front
    from psf_gym.wrappers import PSFSafetyWrapper

    env = PSFSafetyWrapper(gym.make(env_id))
    try:
        env.reset(seed=0)
        f = env.safety_filter
        q = np.asarray(env.unwrapped.joint_positions(), dtype=np.float64)
        v = np.zeros(f.n)
        ctx = reference_front(f, q, v, env.psf, 0.0, None)[3]
        if ctx is None:
            raise RuntimeError("warm-up: the filter returned no context to search from")
        # (Unit gradients: the stand-in field is flat, and the search needs a direction.)
        ctx = ctx._replace(gradient=np.ones_like(ctx.gradient))
        qp = f.builder.build(ctx, v)
        line_search(f, ctx, qp, v)
        f.cbf.certify(ctx, qp, f._rows.start, f.builder.lift(v), f._margin, np.empty(f.n))
    finally:
        env.close()


_WARMERS = {"poisson": warm_poisson, "envs": warm_envs}


def warm_up(parts: Sequence[str] = PARTS, parallel: bool = True) -> dict[str, float]:
    """Run the given parts, each in its own process (side by side when ``parallel``).

    Returns:
        Wall time of each part [s].

    Raises:
        ValueError: If a part is unknown.
        RuntimeError: If a part's process failed (its output is in the message).
    """
    unknown = [p for p in parts if p not in _WARMERS]
    if unknown:
        raise ValueError(f"unknown warm-up part(s) {unknown}; valid: {list(PARTS)}")
    start = time.perf_counter()
    times: dict[str, float] = {}
    running: dict[str, subprocess.Popen] = {}
    failures = []
    pending = list(parts)
    while pending or running:
        if pending and (parallel or not running):
            part = pending.pop(0)
            running[part] = subprocess.Popen(
                [sys.executable, "-m", "psf_gym.warmup", "--part", part, "--in-process"],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            continue
        for part, proc in list(running.items()):
            if proc.poll() is not None:
                out = proc.stdout.read() if proc.stdout else ""
                proc.wait()
                times[part] = time.perf_counter() - start
                del running[part]
                if proc.returncode:
                    failures.append(f"warm-up part {part!r} failed (exit {proc.returncode}):"
                                    f"\n{out}")
        time.sleep(0.05)
    if failures:
        raise RuntimeError("\n".join(failures))
    return times


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", action="append", choices=PARTS,
                    help="part to run (repeatable; default: all, side by side)")
    ap.add_argument("--serial", action="store_true", help="one part after the other")
    ap.add_argument("--in-process", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    parts = args.part or list(PARTS)
    if args.in_process:
        # The parts compile overlapping kernels side by side: numba's index saves must not
        # interleave (psf_gym._numba_cache).
        serialize_cache_saves()
        for part in parts:
            _WARMERS[part]()
        return 0
    for part, seconds in warm_up(parts, parallel=not args.serial).items():
        print(f"{part}: compiled (or loaded) in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
