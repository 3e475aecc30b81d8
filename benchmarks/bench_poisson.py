"""Benchmark of psf_gym.poisson.solve on the default workspace with ~10 buffered obstacles.

Scene: (-1, 1)^2 x (0, 2) m at 100^3 (``--grid 50`` for 50^3), 5 spheres + 5 boxes inflated by
0.15 m, border cells not free. Figures (medians of many repeats, after compilation):

* cold solve to 1e-6 relative residual: multigrid (split red-black layout on the finest level,
  :mod:`psf_gym.poisson._split`) on the default threads ("auto": all cores while the machine is
  otherwise idle) and on 1 thread, vs the previous natural-layout multigrid
  (``multigrid.SPLIT_FINE = False``, same iteration) and red-black SOR (the paper's);
* warm update to 1e-4 from the previous 1e-6 solution after ONE obstacle or ALL obstacles moved
  1 cm: the windowed local update (default path) vs the global warm multigrid
  (``local.ENABLED = False``) vs warm red-black SOR;
* the torch backend on the CPU at <= 50^3 (and at full size on CUDA when available).

Also printed: the per-kernel times of one V-cycle on the finest level, the bytes one cycle moves
and the machine's copy bandwidth measured in the same run (the roofline of a cycle).

Run: ``python benchmarks/bench_poisson.py [--grid 50] [--repeats N] [--threads T|auto]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from psf_gym import poisson
from psf_gym.poisson import local, multigrid
from psf_gym.poisson.hierarchy import get_hierarchy, invalidate_cache

INFLATE = 0.15
MOVE = 0.01


def _shapes(seed: int = 7):
    """Five spheres and five boxes as (kind, centre (3,), size) tuples [m]."""
    rng = np.random.default_rng(seed)
    out = []
    for n in range(10):
        c = rng.uniform([-0.7, -0.7, 0.3], [0.7, 0.7, 1.7])
        if n % 2 == 0:
            out.append(("sphere", c, float(rng.uniform(0.06, 0.14))))
        else:
            out.append(("box", c, rng.uniform(0.04, 0.12, size=3)))
    return out


def _directions(seed: int = 11) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(10, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def free_mask(n: int, offset: float = 0.0, moved: int | None = None) -> np.ndarray:
    """Free mask of the scene with obstacles moved by ``offset`` [m] along their directions.

    Args:
        n: Cells per axis.
        offset: Displacement [m].
        moved: Index of the one obstacle that moves (None: all of them).

    Uses ``psf_gym.grid.VoxelGrid.rasterize`` when available, else an exact numpy fallback
    (same rule: a cell is blocked iff its centre is within ``INFLATE`` of a shape).
    """
    shapes = [(k, c + (offset if moved in (None, i) else 0.0) * d, s)
              for i, ((k, c, s), d) in enumerate(zip(_shapes(), _directions(), strict=True))]
    try:
        from psf_gym.geometry import Box, Sphere
        from psf_gym.grid import VoxelGrid

        grid = VoxelGrid((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (n, n, n))
        prims = [Sphere(c, s) if k == "sphere" else Box(c, s) for k, c, s in shapes]
        occ = grid.rasterize(prims, inflate=INFLATE)
    except ImportError:
        occ = _fallback_occupancy(n, shapes)
    free = ~occ
    free[[0, -1], :, :] = False
    free[:, [0, -1], :] = False
    free[:, :, [0, -1]] = False
    return free


def _fallback_occupancy(n: int, shapes) -> np.ndarray:
    s = 2.0 / n
    ax = -1.0 + (np.arange(n) + 0.5) * s
    p = np.stack(np.meshgrid(ax, ax, ax + 1.0, indexing="ij"), axis=-1)
    occ = np.zeros((n, n, n), dtype=bool)
    for kind, c, size in shapes:
        if kind == "sphere":
            sd = np.linalg.norm(p - c, axis=-1) - size
        else:
            q = np.abs(p - c) - size
            sd = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        occ |= sd <= INFLATE
    return occ


_P10: dict[int, float] = {}


def _median_ms(fn, repeats: int, setup=None) -> tuple[float, object]:
    """Median wall time [ms] of ``fn`` after one warm-up call (its 10th percentile, the
    uncontended time on a shared machine, goes to ``_P10[id(fn)]``)."""
    out = fn()  # compile / warm caches
    times = []
    for _ in range(repeats):
        if setup is None:
            # Every timed solve rebuilds the multigrid hierarchy, as after a real obstacle move.
            invalidate_cache()
        else:
            setup()
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    _P10[id(fn)] = 1e3 * float(np.percentile(times, 10))
    return 1e3 * float(np.median(times)), out


def _kernel_profile(free: np.ndarray, spacing: float, repeats: int) -> dict:
    """Median [ms] of each finest-level kernel of one cycle, the bytes moved, the bandwidth."""
    import numba

    hier = get_hierarchy(free.shape)
    hier.build(free, spacing)
    fine, coarse = hier.split_fine(), hier.levels[1]
    levels = [fine, *hier.levels[1:]]
    out: dict = {}
    with poisson._threads.kernel_threads():
        out["kernel_threads"] = numba.get_num_threads()
        cases = {
            "sweeps_x2": lambda: fine.sweep(fine.dummy, -1.0, True, 1.15, 2),
            "residual_restrict": lambda: fine.restrict_residual(fine.dummy, -1.0, True, coarse),
            "prolong": lambda: fine.add_prolonged(coarse),
            "coarse_correction": lambda: multigrid._correction_cycle(levels, 1, 1.15),
        }
        for key, fn in cases.items():
            out[f"kernel_{key}_ms"] = _median_ms(fn, repeats, setup=lambda: None)[0]
        a = np.ones(fine.x.size)
        b = np.empty_like(a)
        copy_ms = _median_ms(lambda: np.copyto(b, a), repeats, setup=lambda: None)[0]
    out["copy_bandwidth_gbs"] = 2 * a.nbytes / (copy_ms * 1e-3) / 1e9
    # Finest level per cycle: restriction reads x + m; prolongation reads/writes x + m; the
    # fused double sweep reads/writes x + m; coarse levels add ~1/7 (geometric series of 1/8).
    per_cell = (8 + 1) + (16 + 1) + (16 + 1)
    out["cycle_bytes_mb"] = per_cell * fine.x.size * (1 + 1 / 7) / 1e6
    return out


def main(grid: int = 100, repeats: int = 21, threads: int | str | None = None) -> dict:
    """Run the benchmark; print a table and return the figures [ms] and iteration counts.

    Args:
        grid: Cells per axis.
        repeats: Timed repeats of the fast cases (SOR and torch use a quarter, at least 3).
        threads: numba threads of the Poisson kernels (default: the solver's "auto").
    """
    if threads is not None:
        poisson.set_threads(threads)
    spacing = 2.0 / grid
    free0 = free_mask(grid)
    moves = {"all": free_mask(grid, MOVE), "one": free_mask(grid, MOVE, moved=0)}
    ref = poisson.solve(free0, spacing, tol=1e-6)
    res: dict = {"grid": grid, "free_cells": int(free0.sum()), "threads": poisson.get_threads(),
                 "thread_mode": poisson._threads.thread_mode()}
    for key, free1 in moves.items():
        res[f"changed_cells_{key}"] = int(np.count_nonzero(free0 != free1))
    slow = max(3, repeats // 4)

    def run(key, reps=repeats, setup=None, **kw):
        fn = lambda: poisson.solve(**kw)  # noqa: E731
        ms, out = _median_ms(fn, reps, setup)
        res[key + "_ms"] = ms
        res[key + "_p10_ms"] = _P10[id(fn)]
        res[key + "_iterations"] = out.iterations
        res[key + "_residual"] = out.residual
        return ms

    def previous_state():
        # The dynamic-scene loop: the cached mask is that of the step before the move.
        poisson.solve(free0, spacing, tol=1e-6, initial=ref.h)

    run("cold_multigrid", free=free0, spacing=spacing, tol=1e-6)
    mode = poisson._threads.thread_mode()
    poisson.set_threads(1)
    try:
        run("cold_multigrid_1thread", free=free0, spacing=spacing, tol=1e-6)
    finally:
        poisson.set_threads(mode)
    multigrid.SPLIT_FINE = False
    try:
        run("cold_multigrid_natural", free=free0, spacing=spacing, tol=1e-6)
    finally:
        multigrid.SPLIT_FINE = True
    run("cold_sor", slow, free=free0, spacing=spacing, tol=1e-6, method="sor")
    for key, free1 in moves.items():
        warm = {"free": free1, "spacing": spacing, "tol": 1e-4, "initial": ref.h}
        run(f"warm_local_{key}", setup=previous_state, **warm)
        local.ENABLED = False
        try:
            run(f"warm_global_{key}", **warm)
        finally:
            local.ENABLED = True
        res[f"local_speedup_vs_global_{key}"] = (res[f"warm_global_{key}_ms"]
                                                 / res[f"warm_local_{key}_ms"])
        res[f"local_speedup_vs_cold_sor_{key}"] = res["cold_sor_ms"] / res[f"warm_local_{key}_ms"]
    run("warm_sor_all", slow, free=moves["all"], spacing=spacing, tol=1e-4, initial=ref.h,
        method="sor")
    # torch's whole-grid red-black SOR is a GPU method: on the CPU it is timed at <= 50^3.
    nt = min(grid, 50)
    free_t = free0 if nt == grid else free_mask(nt)
    run(f"cold_torch_cpu_{nt}", 3, free=free_t, spacing=2.0 / nt, tol=1e-6, method="torch",
        device="cpu")
    try:
        import torch

        if torch.cuda.is_available():
            run("cold_torch_cuda", free=free0, spacing=spacing, tol=1e-6, method="torch",
                device="cuda")
            run("warm_torch_cuda", free=moves["all"], spacing=spacing, tol=1e-4, initial=ref.h,
                method="torch", device="cuda")
    except ImportError:
        pass
    res["cold_speedup_vs_sor"] = res["cold_sor_ms"] / res["cold_multigrid_ms"]
    res["cold_speedup_vs_natural"] = res["cold_multigrid_natural_ms"] / res["cold_multigrid_ms"]
    res.update(_kernel_profile(free0, spacing, repeats))
    _print(res, repeats)
    return res


def _load() -> str:
    try:
        with open("/proc/loadavg") as fh:
            return " ".join(fh.read().split()[:4])
    except OSError:
        return "unknown"


def _print(res: dict, repeats: int) -> None:
    n = res["grid"]
    print(f"Poisson solve, {n}^3 grid, {res['free_cells']} free cells, threads "
          f"{res['thread_mode']} ({res['threads']} at start); a 1 cm move changes "
          f"{res['changed_cells_one']} (one obstacle) / "
          f"{res['changed_cells_all']} (all) cells; median of {repeats} (SOR/torch: fewer)")
    print(f"{'case':<26}{'median [ms]':>12}{'p10 [ms]':>10}{'iters':>7}{'residual':>10}")
    for key in [k[:-3] for k in res if k.endswith("_ms") and k[:-3] + "_p10_ms" in res]:
        print(f"{key:<26}{res[key + '_ms']:>12.2f}{res[key + '_p10_ms']:>10.2f}"
              f"{res[key + '_iterations']:>7d}{res[key + '_residual']:>10.1e}")
    print(f"load average (1, 5, 15 min; runnable/total): {_load()}")
    print(f"cold: multigrid is {res['cold_speedup_vs_sor']:.1f}x faster than red-black SOR, "
          f"{res['cold_speedup_vs_natural']:.2f}x faster than the natural-layout multigrid")
    for key in ("one", "all"):
        print(f"warm, {key} moved: local update {res[f'local_speedup_vs_global_{key}']:.2f}x vs "
              f"global warm multigrid, {res[f'local_speedup_vs_cold_sor_{key}']:.1f}x vs cold SOR")
    kernels = {k[7:-3]: v for k, v in res.items() if k.startswith("kernel_") and k.endswith("_ms")}
    print(f"finest-level kernels of one cycle ({res['kernel_threads']} thread(s), median ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in kernels.items()))
    cyc = sum(kernels.values())
    print(f"one cycle moves ~{res['cycle_bytes_mb']:.0f} MB; copy bandwidth "
          f"{res['copy_bandwidth_gbs']:.1f} GB/s -> bandwidth floor "
          f"{res['cycle_bytes_mb'] / res['copy_bandwidth_gbs']:.2f} ms vs {cyc:.2f} ms measured")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=100, help="cells per axis (default 100)")
    ap.add_argument("--repeats", type=int, default=21, help="timed repeats per case")
    ap.add_argument("--threads", default=None, help="Poisson kernel threads (int or 'auto')")
    args = ap.parse_args()
    th = args.threads
    main(args.grid, args.repeats, th if th in (None, "auto") else int(th))
