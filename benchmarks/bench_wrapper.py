"""Benchmark of the filtered environment: steps/s and the per-step PSF pipeline by stage.

Static scene: raw env vs PSF-filtered env steps per second (same process, same seed, same
adversarial nominal actions, rounds alternating between the two), and the median of the rounds'
ratios. Dynamic scene: the whole per-step pipeline (occupancy + buffer + warm Poisson update +
interior grading and ∂h/∂t + QP) broken down by stage, at the 100³ grid with ε = 0.1 for
several warm tolerances (same run, ratio against 1e-4, the wrapper's default before session 6;
with the largest error of the warm h against a tight solve of the same free set, relative to
max h), with session 16's loose update (``wcycle16``: the W-cycle every step instead of
V-cycles while they have headroom, ``psf_gym.poisson.mixed.LOOSE_V``), on the whole grid
(``nocrop``: session 14's solve domain instead of the free cells' bounding box,
``psf_gym.poisson._crop``, with this session's kernels; every earlier variant below runs on
the whole grid too), with session 13's step around the solver (``session13``: the
first free layer's mean a dense pass, the geom shapes built and validated anew every step, the
thread count re-read at every kernel group), with session 12's coarse lists and shell threads
(``lists12``: extrapolation lists deferred again after every hierarchy patch instead of kept,
the shell serial below 65,536 free cells), with the loose update restricting its whole start
residual instead of carrying the last restriction over (``mixed.CARRY_RESTRICTION = False``,
session 8's), with session 7's warm start (a float64 base with float32 corrections instead of
the float32 loose update of ``psf_gym.poisson.mixed.solve_loose``: ``mixed.LOOSE = False``),
with session 6's (the windowed update of ``psf_gym.poisson.local`` switched on, the shell
relaxation at radius 6, 10 passes, ω 1.4), with session 5's (windows, no shell:
``multigrid.SHELL = False``), and at 50³ and at ε = 0.05 with the wrapper's default
(``WARM_TOL``, 3e-3), and with the UR5e obstacle arm (seven mesh hulls rasterized per step;
only where robosuite's assets are installed, e.g. ``.venv-robosuite/bin/python
benchmarks/bench_wrapper.py``). Medians over the steps of a rollout (and the total's 95th
percentile and maximum, the tail a fixed control rate must absorb); the 100³ rows at ε = 0.1
run three rollouts each, round-robin, so that load drift (and the solver's load-dependent
thread count) hits them alike. Then the field stage alone at 100³ (interior grading + ∂h/∂t,
what runs around the solve) on two successive free sets of the moving scene, ours (the
extension written over the solve's own array, occupied cells only) against session 14's (a fill
pass from the solve into a fresh array), session 13's (that, and the first free layer's mean a
dense pass instead of a gather over its kept rows), session 10's (full labels fused with the
fill, no labels kept) and the previous implementation (raster-sweep layers into fresh arrays, a
copying ``update`` and the ∂h/∂t samples it computed).

Run: ``python benchmarks/bench_wrapper.py [--steps N] [--quick]``.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager
from functools import partial

import gymnasium as gym
import numba as nb
import numpy as np

import psf_gym.envs  # noqa: F401
import psf_gym.pipeline as pipeline_mod
from psf_gym.envs import ENV_IDS
from psf_gym.envs import obstacle_sim as osim
from psf_gym.field import SafetyFunction
from psf_gym.integrations.robosuite._compat import RobosuiteUnavailableError
from psf_gym.interior import (
    INTERIOR_LAYERS,
    _fill,
    _first_free_mean,
    extend_interior,
    extend_interior_in_place,
    extend_interior_into,
)
from psf_gym.layer_labels import LayerLabels
from psf_gym.poisson import _crop, _patch, _shell, _threads, local, mixed, multigrid, solve
from psf_gym.poisson.level import set_lists
from psf_gym.wrappers import PSFSafetyWrapper
from psf_gym.wrappers.psf_safety import WARM_TOL

CLUTTER, DYNAMIC = ENV_IDS[0], ENV_IDS[1]
WARM_TOLS = (1e-4, 3e-3, 1e-2)


def _actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Saturated random actions held for 20 steps: the filter intervenes often.
    held = rng.choice([-1.0, 1.0], size=(n // 20 + 1, 7)).astype(np.float32)
    return np.repeat(held, 20, axis=0)[:n]


def _steps_per_second(env: gym.Env, actions: np.ndarray, seed: int = 0) -> float:
    """Steps/s of one rollout of ``actions`` (reset with ``seed`` at the start and on ends)."""
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=seed)
    return len(actions) / (time.perf_counter() - t0)


def static_throughput(steps: int, repeats: int) -> dict:
    """Raw vs filtered steps/s on the static clutter scene: rounds alternate between the two
    (same seed per round), so that this shared machine's load bursts hit both; the ratio is
    the median of the rounds' ratios."""
    actions = _actions(steps)
    raw = gym.make(CLUTTER).unwrapped  # no wrappers at all: the fastest baseline
    filtered = PSFSafetyWrapper(gym.make(CLUTTER).unwrapped)
    _steps_per_second(filtered, actions[:20])  # compile and warm up
    _steps_per_second(raw, actions[:20])
    rounds = [(_steps_per_second(raw, actions, r), _steps_per_second(filtered, actions, r))
              for r in range(repeats)]
    raw_sps, filt_sps = (float(np.median(v)) for v in zip(*rounds, strict=True))
    return {"raw_steps_per_s": raw_sps, "filtered_steps_per_s": filt_sps,
            "ratio": float(np.median([f / r for r, f in rounds]))}


class _DenseMeanLabels(LayerLabels):
    """Session 13's field stage: labels kept, the first free layer's mean a dense pass."""

    def first_free_mean(self, h: np.ndarray) -> float:
        return float(_first_free_mean(h, self._free.view(np.uint8)))


@contextmanager
def _warm_start(variant: tuple | None):
    """Temporarily switch to an earlier warm start ``(windows, shell, loose, carry[,
    lists12[, session13]])``, each on the whole grid (no crop to the free cells' box,
    ``psf_gym.poisson._crop``, session 15's): the windowed update on/off, the shell
    relaxation's (radius, passes, ω) or None for no shell, the float32 loose warm update
    (``mixed.LOOSE``) on/off, the carried-over restriction of the loose update
    (``mixed.CARRY_RESTRICTION``) on/off, (``lists12``) session 12's coarse lists and shell
    threads: each hierarchy patch defers the extrapolation lists again (dense first use)
    instead of updating the kept ones, and the shell relaxes on one thread below 65,536 free
    cells, and (``session13``) session 13's step around the solver: the first free layer's
    mean a dense pass, every geom shape built and validated anew each step, the thread count
    re-read from ``/proc/loadavg`` at every kernel group, the unchanged-mask test by
    ``np.array_equal``; ``variant`` None keeps the defaults, ``"wcycle16"`` only switches
    the loose update to the W-cycle every step (session 16's)."""
    if variant is None:
        yield
        return
    if variant == "wcycle16":  # the loose update's W-cycle every step, all else the default
        saved_v = mixed.LOOSE_V
        mixed.LOOSE_V = False
        try:
            yield
        finally:
            mixed.LOOSE_V = saved_v
        return
    windows, shell, loose, carry = variant[:4]
    lists12 = len(variant) > 4 and variant[4]
    session13 = len(variant) > 5 and variant[5]
    saved = (local.ENABLED, multigrid.SHELL, _shell.RADIUS, _shell.PASSES, _shell.OMEGA,
             mixed.LOOSE, mixed.CARRY_RESTRICTION, _shell.PARALLEL_MIN_FREE,
             _patch._patch_lists, LayerLabels.first_free_mean, osim.GeomShapes.__call__,
             _threads.RECHECK_S, pipeline_mod.masks_equal, _crop.ENABLED)
    _crop.ENABLED = False
    if session13:
        LayerLabels.first_free_mean = _DenseMeanLabels.first_free_mean
        osim.GeomShapes.__call__ = lambda self, data: osim.geom_shapes(self._model, data,
                                                                        self.geoms)
        _threads.RECHECK_S = 0.0
        pipeline_mod.masks_equal = np.array_equal
    local.ENABLED, multigrid.SHELL, mixed.LOOSE = windows, shell is not None, loose
    mixed.CARRY_RESTRICTION = carry
    if shell is not None:
        _shell.RADIUS, _shell.PASSES, _shell.OMEGA = shell
    if lists12:
        _shell.PARALLEL_MIN_FREE = 65536
        _patch._patch_lists = lambda parent, coarse, cells: set_lists(parent, coarse)
    try:
        yield
    finally:
        (local.ENABLED, multigrid.SHELL, _shell.RADIUS, _shell.PASSES, _shell.OMEGA,
         mixed.LOOSE, mixed.CARRY_RESTRICTION, _shell.PARALLEL_MIN_FREE,
         _patch._patch_lists, LayerLabels.first_free_mean, osim.GeomShapes.__call__,
         _threads.RECHECK_S, pipeline_mod.masks_equal, _crop.ENABLED) = saved


BASELINES = {"wcycle16": "wcycle16",
             "nocrop": (False, (8, 6, 1.3), True, True),
             "session13": (False, (8, 6, 1.3), True, True, False, True),
             "lists12": (False, (8, 6, 1.3), True, True, True),
             "nocarry": (False, (8, 6, 1.3), True, False),
             "session7": (False, (8, 6, 1.3), False, False),
             "session6": (True, (6, 10, 1.4), False, False),
             "noshell": (True, None, False, False)}
"""Earlier warm starts timed in the same run: session 16's loose update (``wcycle16``: the
W-cycle every step instead of V-cycles while they have headroom, ``mixed.LOOSE_V``; the
default otherwise), then, all on the whole grid: the default otherwise (``nocrop``, session
14's solve domain), session 13's step around the solver (the default
solver), session 12's coarse lists and shell threads (the default warm start otherwise), the
loose update restricting its whole start residual (session 8's, on this session's field and
shell code), session 7's default (the float64 base with a float32 correction), session 6's,
session 5's (no shell)."""


def _dynamic_rows(resolution: float, eps: float, steps: int, warm_tol: float,
                  error_checks: int, env_kwargs: dict | None = None
                  ) -> tuple[list[dict], list[float], int, int]:
    """Per-step stage times [ms] of one filtered rollout (held-still robot, seed 0), the
    errors of the warm h against a tight solve, the grid size and the movable samples."""
    env = PSFSafetyWrapper(gym.make(DYNAMIC, **(env_kwargs or {})), resolution=resolution,
                           eps=eps, warm_tol=warm_tol)
    env.reset(seed=0)
    rows, errors = [], []
    for n, a in enumerate(np.zeros((steps, 7), dtype=np.float32)):
        _, _, term, trunc, info = env.step(a)
        bt = env._last_times
        rows.append({**info["psf"]["time_ms"], "solve": bt.poisson, "field": bt.field,
                     "cycles": bt.iterations})
        if n >= 5 and len(errors) < error_checks and n % 5 == 0:
            pipe = env.pipeline
            exact = solve(pipe.free, env.grid.spacing, tol=1e-9).h
            errors.append(float(np.abs(pipe.solution - exact).max() / exact.max()))
        if term or trunc:
            env.reset(seed=1)
    shape, samples = env.grid.shape[0], int(env.samples.movable.sum())
    env.close()
    return rows[5:], errors, shape, samples  # the first steps warm caches up


def _summary(rows: list[dict], errors: list[float], grid: int, samples: int,
             warm_tol: float) -> dict:
    out = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    totals = [r["total"] for r in rows]
    # The tail matters at a fixed control rate: the 95th percentile and the slowest step.
    out.update(total_p95=float(np.percentile(totals, 95)), total_max=float(np.max(totals)))
    out.update(grid=grid, samples=samples, warm_tol=warm_tol,
               max_rel_error=max(errors) if errors else float("nan"))
    return out


def dynamic_pipeline(resolution: float, eps: float, steps: int, warm_tol: float = WARM_TOL,
                     error_checks: int = 0, env_kwargs: dict | None = None) -> dict:
    """Median per-stage times [ms] of the filtered dynamic scene, cycles per step, and (with
    ``error_checks`` > 0) the largest error of the warm h against a tight solve."""
    rows, errors, grid, samples = _dynamic_rows(resolution, eps, steps, warm_tol, error_checks,
                                                env_kwargs)
    return _summary(rows, errors, grid, samples, warm_tol)


def dynamic_rounds(configs: dict, steps: int, rounds: int) -> dict:
    """:func:`dynamic_pipeline` at 100³, ε = 0.1 for several warm starts, run round-robin.

    Args:
        configs: name -> (warm_tol, variant) (see :func:`_warm_start`).
        steps: Steps per rollout.
        rounds: Rollouts per configuration, interleaved so that machine-load drift (and the
            solver's load-dependent thread count) hits every configuration alike.

    Returns:
        name -> medians over all rounds' steps.
    """
    acc: dict = {name: ([], [], 0, 0) for name in configs}
    for _ in range(rounds):
        for name, (tol, variant) in configs.items():
            with _warm_start(variant):
                rows, errors, grid, samples = _dynamic_rows(0.02, 0.1, steps, tol, 1)
            acc[name] = (acc[name][0] + rows, acc[name][1] + errors, grid, samples)
    return {name: _summary(rows, errors, grid, samples, configs[name][0])
            for name, (rows, errors, grid, samples) in acc.items()}


@nb.njit(cache=True)
def _previous_layers(free, layers, label):
    # The previous labelling (two raster sweeps over the half-neighbourhoods), the baseline.
    nx, ny, nz = free.shape
    cap = layers + 1
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if free[i, j, k]:
                    label[i, j, k] = 0
                    continue
                d = cap
                if i > 0:
                    d = min(d, label[i - 1, j, k] + 1)
                if j > 0:
                    d = min(d, label[i, j - 1, k] + 1)
                if k > 0:
                    d = min(d, label[i, j, k - 1] + 1)
                label[i, j, k] = d
    for i in range(nx - 1, -1, -1):
        for j in range(ny - 1, -1, -1):
            for k in range(nz - 1, -1, -1):
                d = label[i, j, k]
                if d == 0:
                    continue
                if i < nx - 1:
                    d = min(d, label[i + 1, j, k] + 1)
                if j < ny - 1:
                    d = min(d, label[i, j + 1, k] + 1)
                if k < nz - 1:
                    d = min(d, label[i, j, k + 1] + 1)
                label[i, j, k] = d


def field_stage(repeats: int) -> dict:
    """Interior grading + ∂h/∂t at 100³ on two successive dynamic-scene free sets (each call
    switches to the other: one step's change): ours (the extension written over the solve's
    own fresh array, occupied cells only, :func:`psf_gym.interior.extend_interior_in_place`;
    the labels kept and updated in the box around the change,
    :class:`psf_gym.layer_labels.LayerLabels`, with the first free layer's rows,
    :mod:`psf_gym.first_free`) vs session 14's (a fill pass that reads the solve and writes
    the field's fresh array, :func:`psf_gym.interior.extend_interior_into`) vs session 13's
    (that, and the first free layer's mean a dense pass over mask and h) vs session 10's (the
    full labels, fused slab by slab with the fill) vs the previous implementation. The copy
    of the solve that ours writes over is made outside the timed call (in the pipeline it is
    the solve's answer)."""
    env = PSFSafetyWrapper(gym.make(DYNAMIC), resolution=0.02)
    env.reset(seed=0)
    masks = []
    for _ in range(2):
        env.step(np.zeros(7, dtype=np.float32))
        masks.append(env.pipeline.free.copy())
    grid = env.grid
    env.close()
    sols = [solve(free, grid.spacing).h for free in masks]
    psf = SafetyFunction(grid, extend_interior(sols[0], masks[0]))
    clock = [0.0]
    kept = {"ours": LayerLabels(), "session14": LayerLabels(), "session13": _DenseMeanLabels()}
    for labels in kept.values():
        labels.labels(masks[0], INTERIOR_LAYERS + 1)
    calls = dict.fromkeys(("ours", "session14", "session13", "session10", "previous"), 0)

    def switch(name: str) -> int:  # each case alternates between the two masks
        calls[name] += 1
        clock[0] += 0.01
        return calls[name] % 2

    def in_place():
        n = switch("ours")
        h = sols[n].copy()  # (untimed: the solve's fresh answer)
        return partial(psf.advance, clock[0], partial(
            extend_interior_in_place, free=masks[n], layers=INTERIOR_LAYERS,
            labels=kept["ours"]), out=h)

    def into(name: str):
        n = switch(name)
        labels = kept.get(name)  # (session 10's: none kept)
        return partial(psf.advance, clock[0], partial(
            extend_interior_into, sols[n], masks[n], INTERIOR_LAYERS, labels=labels))

    def previous():
        n = switch("previous")

        def run() -> None:
            free, h = masks[n], sols[n]
            label = np.empty(grid.shape, dtype=np.int16)
            _previous_layers(free, INTERIOR_LAYERS, label)
            out = np.empty_like(h)
            slope = max(float(_first_free_mean(h, free.view(np.uint8))), 0.0)
            _fill(h, label, slope, INTERIOR_LAYERS, out)
            psf.update(out, clock[0])
            psf.dhdt_field  # noqa: B018 (the ∂h/∂t samples, which the session-3 update made)
        return run

    cases = {"ours": in_place, "session14": partial(into, "session14"),
             "session13": partial(into, "session13"), "session10": partial(into, "session10"),
             "previous": previous}
    times: dict[str, list[float]] = {k: [] for k in cases}
    for setup in cases.values():
        setup()()
    for _ in range(repeats):  # interleaved: all see the same machine load
        for name, setup in cases.items():
            run = setup()
            t0 = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - t0)
    assert all(labels.last_update == "box" for labels in kept.values())
    res = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    for name in ("previous", "session10", "session13", "session14"):
        res[f"ratio_{name}_vs_ours"] = res[name] / res["ours"]
    return res


def main(quick: bool = False, steps: int | None = None) -> dict:
    steps = steps or (100 if quick else 400)
    figures = {"static": static_throughput(steps, 3 if quick else 9)}
    n_dyn = max(30, steps // 4)
    configs = {f"dynamic_100_eps0.1_tol{tol:g}": (tol, None) for tol in WARM_TOLS}
    # Earlier warm starts at the wrapper's tolerance, in the same rounds.
    configs.update({f"dynamic_100_eps0.1_{name}": (WARM_TOL, variant)
                    for name, variant in BASELINES.items()})
    figures.update(dynamic_rounds(configs, n_dyn, 3))
    for name, res, eps in (("dynamic_50_eps0.1", 0.04, 0.1), ("dynamic_100_eps0.05", 0.02, 0.05)):
        figures[name] = dynamic_pipeline(res, eps, n_dyn)
    try:  # the UR5e obstacle arm (seven mesh hulls rasterized per step) needs robosuite's assets
        figures["dynamic_100_eps0.1_ur5e"] = dynamic_pipeline(
            0.02, 0.1, n_dyn, env_kwargs={"obstacle_arm": "ur5e"})
    except RobosuiteUnavailableError:
        ur5e_note = ("(no UR5e row: robosuite is not installed in this environment; CI's "
                     ".venv-robosuite/bin/python runs this script with it)")
    else:
        ur5e_note = None
    base = figures[f"dynamic_100_eps0.1_tol{WARM_TOLS[0]:g}"]["total"]
    for tol in WARM_TOLS[1:]:
        d = figures[f"dynamic_100_eps0.1_tol{tol:g}"]
        d["ratio_default_vs_this"] = base / d["total"]
    figures["field_stage_100"] = field_stage(20 if quick else 60)
    s = figures["static"]
    print(f"static clutter: raw {s['raw_steps_per_s']:.0f} steps/s, filtered "
          f"{s['filtered_steps_per_s']:.0f} steps/s, ratio {s['ratio']:.2f}")
    print(f"{'dynamic scene':28s} {'grid':>4s} {'N':>4s} {'occ':>6s} {'buffer':>6s} "
          f"{'solve':>7s} {'field':>6s} {'cyc':>4s} {'qp':>6s} {'total':>7s} {'err':>8s}"
          f" {'p95':>7s} {'max':>7s}  [median ms; total's 95th percentile and max]")
    for name, d in figures.items():
        if not name.startswith("dynamic"):
            continue
        print(f"{name:28s} {d['grid']:4d} {d['samples']:4d} {d['occupancy']:6.2f} "
              f"{d['buffer']:6.2f} {d['solve']:7.2f} {d['field']:6.2f} {d['cycles']:4.0f} "
              f"{d['qp']:6.3f} {d['total']:7.2f} {d['max_rel_error']:8.1e} "
              f"{d['total_p95']:7.2f} {d['total_max']:7.2f}")
    for tol in WARM_TOLS[1:]:
        d = figures[f"dynamic_100_eps0.1_tol{tol:g}"]
        print(f"same run: step at warm_tol 1e-4 / warm_tol {tol:g} = "
              f"{d['ratio_default_vs_this']:.2f}x")
    default = figures[f"dynamic_100_eps0.1_tol{WARM_TOL:g}"]["total"]
    for name in BASELINES:
        d = figures[f"dynamic_100_eps0.1_{name}"]
        d[f"ratio_{name}_vs_default"] = d["total"] / default
        print(f"same run: step with the {name} warm start / the default = "
              f"{d[f'ratio_{name}_vs_default']:.2f}x (warm_tol {WARM_TOL:g})")
    if ur5e_note:
        print(ur5e_note)
    else:
        d = figures["dynamic_100_eps0.1_ur5e"]
        d["ratio_ur5e_vs_default"] = d["total"] / default
        print(f"same run: step with the UR5e obstacle arm / the simple arm (default) = "
              f"{d['ratio_ur5e_vs_default']:.2f}x (occupancy {d['occupancy']:.2f} ms)")
    # The default-tolerance row under the name earlier reports used.
    figures["dynamic_100_eps0.1"] = figures[f"dynamic_100_eps0.1_tol{WARM_TOL:g}"]
    f = figures["field_stage_100"]
    print(f"field stage at 100³ (interior + dh/dt, one step's mask change): ours "
          f"{f['ours']:.2f} ms, session 14's (a fill pass into a fresh array) "
          f"{f['session14']:.2f} ms ({f['ratio_session14_vs_ours']:.2f}x), session 13's "
          f"(and a dense first-free mean) {f['session13']:.2f} ms "
          f"({f['ratio_session13_vs_ours']:.2f}x), session 10's (full labels) "
          f"{f['session10']:.2f} ms "
          f"({f['ratio_session10_vs_ours']:.2f}x), previous {f['previous']:.2f} ms "
          f"({f['ratio_previous_vs_ours']:.2f}x)")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    main(quick=args.quick, steps=args.steps)
