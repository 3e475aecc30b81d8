"""Benchmark of psf_gym.poisson.solve on the default workspace with ~10 buffered obstacles.

Scene: (-1, 1)^2 x (0, 2) m at 100^3 (``--grid 50`` for 50^3), 5 spheres + 5 boxes inflated by
0.15 m, border cells not free. Figures (medians of many repeats, after compilation; the
multigrid variants are timed round-robin so that load drift hits them alike):

* cold solve to 1e-6 relative residual: multigrid (mixed precision, :mod:`psf_gym.poisson.mixed`,
  W-cycle on level 1, split red-black layout on the finest level) on the default threads
  ("auto": all cores while the machine is otherwise idle) and on 1 thread, vs the same with
  float64 cycles (``mixed.ENABLED = False``), vs float64 V-cycles on float64 coarse levels
  (``COARSE_GAMMA = 1``, ``level.COARSE_DTYPE = float64``: the previous iteration), vs the
  natural-layout float64 multigrid and red-black SOR (the paper's), and vs the session-3 cycle
  with 2 instead of :data:`~psf_gym.poisson.multigrid.NU_FINE` = 3 fine sweeps (``_nu2``);
* warm update to 1e-4 from the previous 1e-6 solution after ONE obstacle or ALL obstacles moved
  1 cm, in the dynamic-scene loop (the cached mask is the one before the move): the solver's
  default path (``warm_*``: shell relaxation, global float32 cycles, hierarchy patched around
  the change) vs the same with the hierarchy rebuilt (``warm_global_*``), vs float64 warm
  cycles and float64 V-cycles (both rebuilt), vs the opt-in composite update
  (``warm_composite_*``: :mod:`psf_gym.poisson.composite` switched on, hierarchy patched; and
  ``warm_composite_rebuild_*``), vs warm red-black SOR;
* the torch backend on the CPU at <= 50^3 (and at full size on CUDA when available).

Also printed: the per-kernel times of one V-cycle on the finest level, the bytes one cycle moves
and the machine's copy bandwidth measured in the same run (the roofline of a cycle).

Run: ``python benchmarks/bench_poisson.py [--grid 50] [--repeats N] [--threads T|auto]``.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager

import numpy as np

from psf_gym import poisson
from psf_gym.poisson import composite, hierarchy, level, local, multigrid
from psf_gym.poisson import mixed as mixed_mod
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


_STORES: dict = {}
"""Hierarchy caches per coarse-level dtype (the dtype is fixed when a hierarchy is built)."""


@contextmanager
def _config(mixed: bool = True, gamma: int | None = None, split: bool = True,
            local_update: bool = False, threads: int | None = None, coarse=np.float32,
            nu_fine: int | None = None, warm_mixed: bool | None = None,
            composite_update: bool = False, patch: bool = True):
    """Temporarily switch solver variants (the baselines of the same run)."""
    saved = (mixed_mod.ENABLED, multigrid.COARSE_GAMMA, multigrid.SPLIT_FINE, local.ENABLED,
             poisson._threads.thread_mode(), level.COARSE_DTYPE,
             getattr(hierarchy._CACHE, "store", None), multigrid.NU_FINE, mixed_mod.WARM,
             composite.ENABLED, hierarchy.PATCH)
    mixed_mod.ENABLED, multigrid.SPLIT_FINE, local.ENABLED = mixed, split, local_update
    composite.ENABLED, hierarchy.PATCH = composite_update, patch
    if nu_fine is not None:
        multigrid.NU_FINE = nu_fine
    if warm_mixed is not None:
        mixed_mod.WARM = warm_mixed
    if gamma is not None:
        multigrid.COARSE_GAMMA = gamma
    if threads is not None:
        poisson.set_threads(threads)
    if coarse is not level.COARSE_DTYPE:
        _STORES.setdefault(level.COARSE_DTYPE, saved[6] or {})
        level.COARSE_DTYPE = coarse
        hierarchy._CACHE.store = _STORES.setdefault(coarse, {})
    try:
        yield
    finally:
        (mixed_mod.ENABLED, multigrid.COARSE_GAMMA, multigrid.SPLIT_FINE,
         local.ENABLED) = saved[:4]
        poisson.set_threads(saved[4])
        level.COARSE_DTYPE = saved[5]
        multigrid.NU_FINE, mixed_mod.WARM = saved[7], saved[8]
        composite.ENABLED, hierarchy.PATCH = saved[9], saved[10]
        if saved[6] is not None:
            hierarchy._CACHE.store = saved[6]


def _interleaved(cases, repeats: int) -> dict:
    """Time solver variants round-robin (one solve of each per round), so that the load drift
    of a shared machine hits every variant alike and their ratios stay meaningful.

    Args:
        cases: (key, config kwargs of :func:`_config`, setup or None, solve kwargs) tuples;
            ``setup`` None = rebuild the hierarchy before each solve.
        repeats: Timed rounds (after one untimed warm-up round).

    Returns:
        key -> (median [ms], 10th percentile [ms], last PoissonResult).
    """
    times: dict = {c[0]: [] for c in cases}
    outs: dict = {}
    for rnd in range(repeats + 1):
        for key, cfg, setup, kw in cases:
            with _config(**cfg):
                (setup or invalidate_cache)()
                t = time.perf_counter()
                outs[key] = poisson.solve(**kw)
                dt = time.perf_counter() - t
            if rnd:
                times[key].append(dt)
    return {k: (1e3 * float(np.median(v)), 1e3 * float(np.percentile(v, 10)), outs[k])
            for k, v in times.items()}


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
    coarse = hier.levels[1]
    out: dict = {}
    with poisson._threads.kernel_threads():
        out["kernel_threads"] = numba.get_num_threads()
        # The float32 level is the hot path of the (mixed-precision) default; float64 the
        # baseline of the same run.
        kernels: dict = {}
        for tag, fine in (("", hier.split_twin(0)), ("64", hier.split_fine())):
            levels = [fine, *hier.levels[1:]]
            cases = {
                f"sweeps_x{multigrid.NU_FINE}": lambda f=fine: f.sweep(
                    f.dummy, -1.0, True, 1.15, multigrid.NU_FINE),
                "residual_restrict": lambda f=fine: f.restrict_residual(f.dummy, -1.0, True,
                                                                        coarse),
                "prolong": lambda f=fine: f.add_prolonged(coarse),
            }
            if not tag:
                cases["coarse_correction"] = (
                    lambda lv=levels: multigrid._correction_cycle(lv, 1, 1.15))
            for key, fn in cases.items():
                kernels[f"kernel{tag}_{key}_ms"] = fn
        for fn in kernels.values():
            fn()  # compile
        times: dict = {k: [] for k in kernels}
        for _ in range(repeats):  # round-robin, as _interleaved
            for key, fn in kernels.items():
                t = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t)
        out.update({k: 1e3 * float(np.median(v)) for k, v in times.items()})
        a = np.ones(hier.split_fine().x.size)
        b = np.empty_like(a)
        copy_ms = _median_ms(lambda: np.copyto(b, a), repeats, setup=lambda: None)[0]
    out["copy_bandwidth_gbs"] = 2 * a.nbytes / (copy_ms * 1e-3) / 1e9
    # Finest level per cycle: restriction reads x + m; prolongation reads/writes x + m; the
    # (serially fused) sweeps read/write x + m; coarse levels add ~1/7 (series of 1/8).
    w = hier.split_twin(0).x.itemsize
    per_cell = (w + 1) + (2 * w + 1) + (2 * w + 1)
    out["cycle_bytes_mb"] = per_cell * a.size * (1 + 1 / 7) / 1e6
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

    def record(group):
        for key, (ms, p10, out) in _interleaved(group, repeats).items():
            res[key + "_ms"], res[key + "_p10_ms"] = ms, p10
            res[key + "_iterations"], res[key + "_residual"] = out.iterations, out.residual

    cold = {"free": free0, "spacing": spacing, "tol": 1e-6}
    record([("cold_multigrid", {}, None, cold),
            ("cold_multigrid_nu2", {"nu_fine": 2}, None, cold),
            ("cold_multigrid_1thread", {"threads": 1}, None, cold),
            ("cold_multigrid_float64", {"mixed": False}, None, cold),
            ("cold_multigrid_vcycle64", {"mixed": False, "gamma": 1, "coarse": np.float64},
             None, cold),
            ("cold_multigrid_natural", {"mixed": False, "split": False}, None, cold)])
    run("cold_sor", slow, free=free0, spacing=spacing, tol=1e-6, method="sor")
    for key, free1 in moves.items():
        warm = {"free": free1, "spacing": spacing, "tol": 1e-4, "initial": ref.h}
        glob = {"composite_update": False}  # the solver's default while composite is off
        comp = {"composite_update": True}
        record([(f"warm_{key}", glob, previous_state, warm),
                (f"warm_composite_{key}", comp, previous_state, warm),
                (f"warm_composite_rebuild_{key}", {**comp, "patch": False}, previous_state,
                 warm),
                (f"warm_global_{key}", glob, None, warm),
                (f"warm_global_float64_{key}", {**glob, "warm_mixed": False}, None, warm),
                (f"warm_global_vcycle64_{key}",
                 {**glob, "mixed": False, "gamma": 1, "coarse": np.float64}, None, warm)])
        res[f"warm_speedup_vs_rebuild_{key}"] = (res[f"warm_global_{key}_ms"]
                                                 / res[f"warm_{key}_ms"])
        res[f"warm_speedup_vs_composite_{key}"] = (res[f"warm_composite_{key}_ms"]
                                                   / res[f"warm_{key}_ms"])
        res[f"warm_speedup_vs_float64_{key}"] = (res[f"warm_global_float64_{key}_ms"]
                                                 / res[f"warm_{key}_ms"])
        res[f"warm_speedup_vs_cold_sor_{key}"] = res["cold_sor_ms"] / res[f"warm_{key}_ms"]
        res[f"warm_speedup_vs_vcycle64_{key}"] = (res[f"warm_global_vcycle64_{key}_ms"]
                                                  / res[f"warm_{key}_ms"])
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
    res["cold_speedup_vs_float64"] = res["cold_multigrid_float64_ms"] / res["cold_multigrid_ms"]
    res["cold_speedup_vs_vcycle64"] = (res["cold_multigrid_vcycle64_ms"]
                                       / res["cold_multigrid_ms"])
    res["cold_speedup_vs_nu2"] = res["cold_multigrid_nu2_ms"] / res["cold_multigrid_ms"]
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
          f"{res['cold_speedup_vs_natural']:.2f}x faster than the natural-layout multigrid, "
          f"{res['cold_speedup_vs_float64']:.2f}x than its float64 cycles, "
          f"{res['cold_speedup_vs_vcycle64']:.2f}x than float64 V-cycles")
    print(f"cold: {res['cold_speedup_vs_nu2']:.2f}x faster than with 2 fine sweeps per cycle "
          f"(NU_FINE = 2, the session-3 cycle)")
    for key in ("one", "all"):
        print(f"warm, {key} moved: the default path is "
              f"{res[f'warm_speedup_vs_rebuild_{key}']:.2f}x faster than with a rebuilt "
              f"hierarchy, {res[f'warm_speedup_vs_float64_{key}']:.2f}x than float64 cycles, "
              f"{res[f'warm_speedup_vs_vcycle64_{key}']:.2f}x than float64 V-cycles, "
              f"{res[f'warm_speedup_vs_composite_{key}']:.2f}x than the composite update, "
              f"{res[f'warm_speedup_vs_cold_sor_{key}']:.1f}x than cold SOR")
    kernels = {k[7:-3]: v for k, v in res.items() if k.startswith("kernel_") and k.endswith("_ms")}
    k64 = {k[9:-3]: v for k, v in res.items() if k.startswith("kernel64_") and k.endswith("_ms")}
    print(f"kernels of one cycle ({res['kernel_threads']} thread(s), median ms), float32 finest "
          "level: " + ", ".join(f"{k} {v:.2f}" for k, v in kernels.items()))
    print("  same kernels on the float64 finest level: "
          + ", ".join(f"{k} {v:.2f}" for k, v in k64.items()))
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
