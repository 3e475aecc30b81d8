"""Residual fold lists (psf_gym.poisson._fold): bitwise the dense reference on any masks, the
restriction's zeros where the lists do not look, and lists kept current by builds and patches."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym import poisson
from psf_gym.poisson import _coarsen as co
from psf_gym.poisson import _fold
from psf_gym.poisson import _stencil as stn
from psf_gym.poisson.hierarchy import Hierarchy


def _levels(rng, shape, density):
    m = np.zeros(tuple(n + 2 for n in shape), dtype=np.uint8)
    m[1:-1, 1:-1, 1:-1] = rng.random(shape) > density
    cshape = tuple((n + 1) // 2 for n in shape)
    mc = np.zeros(tuple(n + 2 for n in cshape), dtype=np.uint8)
    co.coarsen_mask(m, mc, True)
    return m, mc


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([np.float32, np.float64]))
def test_fold_lists_equal_the_dense_reference(seed, dtype):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(2, 15, 3))
    m, mc = _levels(rng, shape, float(rng.uniform(0.05, 0.6)))
    x = np.zeros(m.shape)
    x[1:-1, 1:-1, 1:-1] = rng.normal(size=shape)
    x *= m
    rc = np.zeros(mc.shape, dtype=dtype)
    # The real producer of what is folded: the fused residual restriction of the finest level.
    stn.residual_restrict_ser(x, m, x, -1.0, True, x, True, 1.0, rc, mc)
    fold = _fold.build(m, mc)
    assert np.all(mc.reshape(-1)[fold.dst] == 0)
    dense, listed = rc.copy(), rc.copy()
    co.fold_blocked(dense, mc, 1.0)
    _fold.apply(listed, fold, 1.0)
    assert dense.tobytes() == listed.tobytes()
    assert np.all(listed[mc == 0] == 0.0)


def test_blocked_cells_without_free_children_restrict_to_zero():
    rng = np.random.default_rng(3)
    m, mc = _levels(rng, (13, 10, 9), 0.5)
    x = np.zeros(m.shape)
    x[1:-1, 1:-1, 1:-1] = rng.normal(size=(13, 10, 9))
    rc = np.full(mc.shape, np.nan)
    stn.residual_restrict_ser(x, m, x, -1.0, True, x, True, 1.0, rc, mc)
    listed = np.zeros(mc.shape, dtype=bool)
    listed.reshape(-1)[_fold.build(m, mc).dst] = True
    inner = (slice(1, -1),) * 3
    blocked_unlisted = (mc[inner] == 0) & ~listed[inner]
    assert blocked_unlisted.any() and np.all(rc[inner][blocked_unlisted] == 0.0)


def test_hierarchy_keeps_fold_lists_current_through_patches(record_calls, monkeypatch):
    from psf_gym.poisson import hierarchy as hierarchy_mod

    # Small grid: the changed boxes (rounded to 8 cells) exceed the default patch limit.
    monkeypatch.setattr(hierarchy_mod, "PATCH_MAX_CELLS", 1.0)
    patched = record_calls(hierarchy_mod, "patch_levels")
    n = 40
    c = (np.arange(n) + 0.5) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")

    def scene(off):
        # Open borders (the ghost ring is the Dirichlet boundary): no coarse level is dropped
        # for being empty, which would make every build a full rebuild.
        return (x - 0.4 - off) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.12**2

    hier = Hierarchy((n, n, n))
    free = scene(0.0)
    h = poisson.solve(free, 1.0 / n, tol=1e-8).h
    for step in range(1, 4):
        free = scene(0.3 * step / n)
        h = poisson.solve(free, 1.0 / n, tol=1e-6, initial=h).h
    assert True in patched  # the warm solves patched the cached hierarchy
    hier.build(free, 1.0 / n)  # a fresh full build: the reference lists
    cached = hierarchy_mod.get_hierarchy((n, n, n))
    assert cached.last_free is not None and np.array_equal(cached.last_free, free)
    for fresh, used in zip(hier.levels[1:], cached.levels[1:], strict=True):
        parent = hier.levels[hier.levels.index(fresh) - 1]
        want = _fold.build(parent.m, fresh.m)
        for a, b in zip(want, used.fold, strict=True):
            np.testing.assert_array_equal(a, b)


def test_deferred_lists_run_dense_first_and_change_no_bit(monkeypatch):
    """Parallel coarse levels defer their lists: the first application after a build runs the
    dense kernels, the next one builds the lists; solves are bitwise those of eager lists."""
    from psf_gym.poisson import _threads
    from psf_gym.poisson import hierarchy as hierarchy_mod
    from psf_gym.poisson import level as level_mod
    from psf_gym.poisson._extrap import build as build_ext
    from psf_gym.poisson._planes import Deferred

    # One thread count for both runs: the residual norms are sums over parallel chunks, whose
    # last bits depend on it (the "auto" mode may switch when the load changes in between).
    monkeypatch.setattr(_threads, "_mode", _threads.get_threads())
    n = 72  # level 1 (36³) runs the parallel kernels: its lists are deferred
    c = (np.arange(n) + 0.5) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")

    def scene(off):
        free = (x - 0.4 - off) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.15**2
        free &= ~((np.abs(x - 0.75) < 0.05) & (z < 0.6))
        return free

    masks = [scene(0.3 * k / n) for k in range(4)]

    def run():
        hierarchy_mod.invalidate_cache()
        out = [poisson.solve(masks[0], 1.0 / n, tol=1e-8)]
        for free in masks[1:]:
            out.append(poisson.solve(free, 1.0 / n, tol=3e-3, initial=out[-1]))
        out.append(poisson.solve(masks[0], 1.0 / n, tol=1e-6, initial=out[-1].h))
        return out

    deferred = run()
    level1 = hierarchy_mod.get_hierarchy((n, n, n)).levels[1]
    assert level1.parallel
    # The last (tight, several-cycle) solve built the lists at their second use: the fresh ones.
    assert not isinstance(level1.ext, Deferred) and not isinstance(level1.fold, Deferred)
    for a, b in zip(build_ext(level1.m, level1.th), level1.ext, strict=True):
        np.testing.assert_array_equal(a, b)
    # A one-cycle loose warm update applies each once: dense only, nothing built.
    poisson.solve(masks[1], 1.0 / n, tol=3e-3, initial=deferred[-1])
    assert isinstance(level1.ext, Deferred) and isinstance(level1.fold, Deferred)
    monkeypatch.setattr(level_mod, "DENSE_FIRST", 0)
    eager = run()
    for a, b in zip(deferred, eager, strict=True):
        np.testing.assert_array_equal(a.h, b.h)
        assert (a.residual, a.iterations) == (b.residual, b.iterations)


def test_kept_extrapolation_lists_change_no_bit_of_a_moving_scene(monkeypatch):
    """A loose warm chain of patches (level 1 parallel) with the kept extrapolation lists
    gives bitwise the answers of dense-first lists rebuilt after every patch."""
    from psf_gym.poisson import _extrap, _patch, _threads
    from psf_gym.poisson import hierarchy as hierarchy_mod
    from psf_gym.poisson.level import set_lists

    monkeypatch.setattr(_threads, "_mode", _threads.get_threads())  # (see above)
    n = 72
    c = (np.arange(n) + 0.5) / n
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    inner = np.zeros((n, n, n), dtype=bool)
    inner[1:-1, 1:-1, 1:-1] = True
    masks = [inner & ((x - 0.3 - k / n) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2 > 0.1**2)
             for k in range(5)]
    patched = []
    patch_levels = hierarchy_mod.patch_levels

    def spy(levels, cells):
        patched.append(patch_levels(levels, cells))
        return patched[-1]

    monkeypatch.setattr(hierarchy_mod, "patch_levels", spy)

    def run(kinds=None):
        hierarchy_mod.invalidate_cache()
        out = [poisson.solve(masks[0], 2.0 / n, tol=1e-6)]
        for k, free in enumerate(masks[1:]):
            out.append(poisson.solve(free, 2.0 / n, tol=3e-3, initial=out[-1]))
            if k == 2 and kinds is not None:  # (the last move empties the 3³ level: rebuilt)
                levels = hierarchy_mod.get_hierarchy((n, n, n)).levels
                kinds.extend((lev.parallel, type(lev.ext)) for lev in levels[1:])
        out.append(poisson.solve(masks[0], 2.0 / n, tol=1e-6, initial=out[-1].h))
        return out

    kinds = []
    kept = run(kinds)
    assert patched[:3] == [True] * 3
    assert kinds[0][0] and all(k is _extrap.KeptExtrapolation for _, k in kinds)
    monkeypatch.setattr(_patch, "_patch_lists", lambda parent, coarse, cells:
                        set_lists(parent, coarse))
    for a, b in zip(kept, run(), strict=True):
        np.testing.assert_array_equal(a.h, b.h)
        assert (a.residual, a.iterations) == (b.residual, b.iterations)
