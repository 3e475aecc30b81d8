"""Tests of the mixed-precision multigrid (float32 cycles, float64 answer), the W-cycle and
the coarse-level boundary extrapolation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_poisson import direct_solve, residual_rel, scene

from psf_gym.poisson import mixed, multigrid, solve


def box(n):
    free = np.ones((n, n, n), bool)
    free[[0, -1]] = False
    free[:, [0, -1]] = False
    free[:, :, [0, -1]] = False
    return free, 1.0 / n


def _history(free, s, cycles):
    return np.array([solve(free, s, tol=1e-14, max_iter=k).residual for k in range(1, cycles)])


def test_box_convergence_factor_below_bound():
    """Obstacle-free box: the W(level 1) cycle reduces the residual by < 0.1 per cycle."""
    free, s = box(48)
    hist = _history(free, s, 7)
    factors = hist[1:] / hist[:-1]
    assert np.all(factors < 0.1), factors
    # The V-cycle (COARSE_GAMMA = 1) is slower: the level-1 solve is what limited it.
    old = multigrid.COARSE_GAMMA
    try:
        multigrid.COARSE_GAMMA = 1
        v_hist = _history(free, s, 7)
    finally:
        multigrid.COARSE_GAMMA = old
    assert v_hist[-1] > 3.0 * hist[-1]


@pytest.mark.parametrize("n", [40, 33])
def test_mixed_cold_matches_float64_solve(n, monkeypatch):
    free, s = scene(n)
    out = solve(free, s, tol=1e-8)
    monkeypatch.setattr(mixed, "ENABLED", False)
    ref = solve(free, s, tol=1e-8)
    for r in (out, ref):
        assert r.converged and r.residual <= 1e-8
        assert r.residual == pytest.approx(residual_rel(r.h, free, s, -1.0), rel=1e-9)
        assert np.all(r.h[~free] == 0.0) and np.all(r.h[free] > 0.0)
    # Both are within residual / lambda_min of the exact solution: 1e-8 relative is ~1e-9 of h.
    np.testing.assert_allclose(out.h, ref.h, rtol=0, atol=1e-8 * ref.h.max())
    # The mixed solve takes no more cycles than the float64 one (float32 does not slow it).
    assert out.iterations <= ref.iterations + 1


def test_phase_one_alone_returns_float32_values_with_honest_residual():
    free, s = scene(32)
    tol = 5.0 * mixed.SWITCH_REL
    out = solve(free, s, tol=tol)
    assert out.converged and out.residual <= tol
    # Phase 1 ends the solve: h is the float64 copy of the float32 iterate, and the reported
    # residual is that of exactly these float64 values.
    np.testing.assert_array_equal(out.h.astype(np.float32).astype(np.float64), out.h)
    assert out.residual == pytest.approx(residual_rel(out.h, free, s, -1.0), rel=1e-9)


def test_refinement_goes_below_the_float32_floor():
    """tol far below float32 resolution: several refinement rounds, still exact residuals."""
    free, s = scene(30)
    out = solve(free, s, tol=1e-11)
    assert out.converged and out.residual <= 1e-11
    assert residual_rel(out.h, free, s, -1.0) <= 1.01e-11
    h32 = solve(free, s, tol=1e-3).h
    assert np.max(np.abs(out.h - direct_solve(free, s))) < 1e-4 * np.max(np.abs(h32 - out.h))


@pytest.mark.parametrize("stage", ["phase1", "refine"])
def test_max_iter_in_either_stage_is_unconverged_and_honest(stage):
    free, s = scene(32)
    cap = 1 if stage == "phase1" else 4
    out = solve(free, s, tol=1e-12, max_iter=cap)
    assert not out.converged and out.iterations == cap
    assert out.residual == pytest.approx(residual_rel(out.h, free, s, -1.0), rel=1e-9)
    assert np.all(out.h[~free] == 0.0)


def _spy_refine(monkeypatch) -> list:
    """The base iterates ``mixed.refine`` is called with, in call order."""
    calls = []
    real = mixed.refine
    monkeypatch.setattr(mixed, "refine", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    return calls


@pytest.mark.parametrize("mixed_warm", [False, True])
def test_warm_start_far_off_and_after_a_move(mixed_warm, monkeypatch):
    monkeypatch.setattr(mixed, "WARM", mixed_warm)
    calls = _spy_refine(monkeypatch)
    free0, s = scene(28)
    free1, _ = scene(28, offset=0.5 / 28)
    ref = direct_solve(free1, s)
    cold = solve(free0, s, tol=1e-6)
    rng = np.random.default_rng(3)
    for initial in (cold.h, 10.0 * rng.random(free1.shape), np.zeros(free1.shape)):
        out = solve(free1, s, initial=initial, tol=1e-7)
        assert out.converged and out.residual <= 1e-7
        assert out.residual == pytest.approx(residual_rel(out.h, free1, s, -1.0), rel=1e-9)
        assert np.all(out.h[~free1] == 0.0)
        assert np.max(np.abs(out.h - ref)) <= 1e-6 * ref.max()
    # Warm refinement starts from the float64 level-0 iterate; by default warm runs float64.
    warm_calls = [x for x in calls if x.dtype == np.float64]
    assert len(warm_calls) == (3 if mixed_warm else 0)


def test_loose_warm_update_runs_on_float32_with_an_exact_residual(monkeypatch):
    """tol >= SWITCH_REL: float32 cycles on a float32 copy of ``initial``, no refinement."""
    calls = _spy_refine(monkeypatch)
    free0, s = scene(28)
    free1, _ = scene(28, offset=0.5 / 28)
    ref = direct_solve(free1, s)
    cold = solve(free0, s, tol=1e-6)
    tol = 3.0 * mixed.SWITCH_REL
    outs = {}
    for loose in (True, False):
        monkeypatch.setattr(mixed, "LOOSE", loose)
        solve(free0, s, initial=cold.h, tol=1e-6)  # the cached mask: the one before the move
        calls.clear()
        out = outs[loose] = solve(free1, s, initial=cold.h, tol=tol)
        assert out.converged and out.residual <= tol
        assert out.residual == pytest.approx(residual_rel(out.h, free1, s, -1.0), rel=1e-9)
        assert np.all(out.h[~free1] == 0.0) and np.all(np.isfinite(out.h))
        assert len(calls) == (0 if loose else 1)
    # The answer is the float64 copy of the float32 iterate, as good as the float64 base's.
    h = outs[True].h
    np.testing.assert_array_equal(h.astype(np.float32).astype(np.float64), h)
    assert outs[True].iterations <= outs[False].iterations
    err = {k: np.max(np.abs(o.h - ref)) for k, o in outs.items()}
    assert err[True] <= 1.1 * err[False] + 1e-6 * ref.max()


def _loose_chain(n, shift, steps, monkeypatch):
    """Loose warm solves (3e-3) of the test scene's sphere moving ``shift`` cells a step:
    each one's (level-1 corrections per cycle, cycles, residual)."""
    from psf_gym.poisson.hierarchy import invalidate_cache

    gammas = []
    real = multigrid._correction_cycle

    def spy(levels, l, omega, gamma1=None):
        if l == 1:
            gammas.append(multigrid.COARSE_GAMMA if gamma1 is None else gamma1)
        real(levels, l, omega, gamma1)

    monkeypatch.setattr(multigrid, "_correction_cycle", spy)
    invalidate_cache()
    free, s = scene(n)
    res = solve(free, s, tol=1e-8)
    out = []
    for k in range(1, steps + 1):
        gammas.clear()
        free, _ = scene(n, offset=shift * k / n)
        res = solve(free, s, initial=res, tol=3e-3)
        assert res.converged and res.residual <= 3e-3
        assert res.residual == pytest.approx(residual_rel(res.h, free, s, -1.0), rel=1e-9)
        out.append((set(gammas), res.iterations, res.residual))
    return out


def test_loose_updates_run_v_cycles_only_with_headroom(monkeypatch):
    """A small change per step: after a one-cycle solve with headroom below tol the next runs a
    V-cycle (one level-1 correction), still in one cycle; a change that one W-cycle only just
    absorbs keeps the W-cycle (a V-cycle would need two); LOOSE_V off: W-cycles only."""
    small = _loose_chain(40, 0.15, 5, monkeypatch)
    assert small[0][0] == {multigrid.COARSE_GAMMA}  # no history yet: the W-cycle
    for (gammas, _, _), prev in zip(small[1:], small[:-1], strict=True):
        headroom = prev[1] == 1 and prev[2] <= mixed.LOOSE_V_HEADROOM * 3e-3
        assert gammas == ({1} if headroom else {multigrid.COARSE_GAMMA})
    assert sum(g == {1} for g, _, _ in small) >= 3 and all(c == 1 for _, c, _ in small)
    hard = _loose_chain(72, 0.3, 3, monkeypatch)
    assert all(g == {multigrid.COARSE_GAMMA} and c == 1 for g, c, _ in hard)
    assert all(rel > mixed.LOOSE_V_HEADROOM * 3e-3 for _, _, rel in hard)
    monkeypatch.setattr(mixed, "LOOSE_V", False)
    assert all(g == {multigrid.COARSE_GAMMA} for g, _, _ in _loose_chain(40, 0.15, 3,
                                                                          monkeypatch))


def test_loose_warm_update_falls_back_to_refinement(monkeypatch):
    """If the float32 cycles stall above tol, refinement goes on from their iterate."""
    from psf_gym.poisson import _split_mixed as km

    free0, s = scene(24)
    free1, _ = scene(24, offset=0.5 / 24)
    cold = solve(free0, s, tol=1e-6)
    real = km.residual_store_restrict_at
    # A cycle that seems to raise the residual: a stall.
    monkeypatch.setattr(km, "residual_store_restrict_at", lambda *a: real(*a) * 1e6)
    calls = _spy_refine(monkeypatch)
    tol = 3.0 * mixed.SWITCH_REL
    out = solve(free1, s, initial=cold.h, tol=tol)
    assert len(calls) == 1 and calls[0].dtype == np.float32
    assert out.converged and out.residual <= tol
    assert out.residual == pytest.approx(residual_rel(out.h, free1, s, -1.0), rel=1e-9)


@pytest.mark.parametrize("mixed_on", [True, False])
@pytest.mark.parametrize("tol", [1e-4, 3e-3])
def test_a_warm_start_worse_than_none_is_dropped(tol, mixed_on, monkeypatch):
    """A finite but huge ``initial`` (beyond float32, or whose squared residual overflows
    float64) is a warm start worse than h = 0: the solve starts cold instead of stopping as
    diverged."""
    monkeypatch.setattr(mixed, "ENABLED", mixed_on)
    free, s = scene(36)
    ref = direct_solve(free, s)
    calls = []
    real = mixed.solve_cold
    monkeypatch.setattr(mixed, "solve_cold", lambda *a: calls.append(1) or real(*a))
    for big in (1e30, -1e300, 1e300):
        calls.clear()
        out = solve(free, s, initial=np.where(free, big, 0.0), tol=tol)
        assert out.converged and out.residual <= tol
        assert out.residual == pytest.approx(residual_rel(out.h, free, s, -1.0), rel=1e-9)
        assert np.all(out.h[~free] == 0.0) and np.all(np.isfinite(out.h))
        assert np.max(np.abs(out.h - ref)) <= 20 * tol * ref.max()
        assert len(calls) == (1 if mixed_on else 0)
    # A good warm start is kept.
    calls.clear()
    out = solve(free, s, initial=ref, tol=tol)
    assert out.converged and out.iterations == 0 and not calls


@pytest.mark.parametrize("method", ["sor", "torch"])
def test_sor_drops_a_warm_start_worse_than_none(method):
    free, s = scene(14)
    cold = solve(free, s, tol=1e-5, method=method)
    for big in (1e30, 1e300):
        out = solve(free, s, initial=np.where(free, big, 0.0), tol=1e-5, method=method)
        assert out.converged and out.residual <= 1e-5
        assert out.iterations == cold.iterations  # the same sweeps from h = 0
        np.testing.assert_allclose(out.h, cold.h, rtol=0, atol=1e-12)


def test_mixed_kernels_defect_and_add():
    from psf_gym.poisson import _extrap as ex
    from psf_gym.poisson import _split_io as sio
    from psf_gym.poisson import _split_mixed as km
    from psf_gym.poisson.hierarchy import Level
    from psf_gym.poisson.split_level import SplitFine

    rng = np.random.default_rng(5)
    shape = (9, 8, 7)
    free = rng.random(shape) < 0.8
    s, bc = 0.1, -1.3
    base = SplitFine(shape, np.float32)
    base.spacing = s
    base.load_mask(free)
    corr = base.twin()
    x = rng.random(shape)
    base.load(base.x, x)
    coarse = Level(tuple((n + 1) // 2 for n in shape), 2 * s, coarse=True)
    x32 = np.where(free, x.astype(np.float32).astype(np.float64), 0.0)
    r2 = km.defect_par(base.x, base.m, bc, 1 / s**2, corr.b, coarse.b)
    expect = residual_rel(x32, free, s, bc) * abs(bc) * np.sqrt(free.sum())
    assert np.sqrt(r2) == pytest.approx(expect, rel=1e-12)
    r = np.empty(shape)
    sio.store(r, corr.b)
    p = np.pad(x32, 1)
    lap = (p[:-2, 1:-1, 1:-1] + p[2:, 1:-1, 1:-1] + p[1:-1, :-2, 1:-1] + p[1:-1, 2:, 1:-1]
           + p[1:-1, 1:-1, :-2] + p[1:-1, 1:-1, 2:] - 6 * x32) / s**2
    np.testing.assert_allclose(r, np.where(free, bc - lap, 0.0).astype(np.float32), rtol=1e-6,
                               atol=1e-4)
    # 8-child mean of the residual (absent children of the odd axes count as 0).
    rp = np.zeros(tuple(2 * ((n + 1) // 2) for n in shape))
    rp[: shape[0], : shape[1], : shape[2]] = np.where(free, bc - lap, 0.0)
    mean = rp.reshape(5, 2, 4, 2, 4, 2).mean(axis=(1, 3, 5))
    np.testing.assert_allclose(coarse.b[1:-1, 1:-1, 1:-1], mean, rtol=1e-6, atol=1e-4)
    e = rng.normal(size=shape) * 1e-3
    corr.load(corr.x, e)
    dst = base.twin(np.float64)
    km.add_into(dst.x, base.x, corr.x)
    h = np.empty(shape)
    dst.store(h)
    e32 = np.where(free, e.astype(np.float32).astype(np.float64), 0.0)
    np.testing.assert_array_equal(h, x32 + e32)
    assert np.all(dst.x[base.m == 0] == 0.0)
    # The fused final test: the residual of exactly the stored float64 h.
    h2 = np.empty(shape)
    r2 = dst.residual_store(bc, h2)
    np.testing.assert_array_equal(h2, h)
    assert np.sqrt(r2) / (abs(bc) * np.sqrt(free.sum())) == pytest.approx(
        residual_rel(h, free, s, bc), rel=1e-12)
    # Sum, store and residual in one pass: bitwise the two-pass result, for a float32 base
    # and for a float64 one (a second refinement round).
    for xb in (base.x, dst.x):
        h3 = np.full(shape, np.nan)
        r3 = km.sum_residual_store(xb, corr.x, corr.m, bc, 1 / s**2, h3)
        ref_sum = dst.twin(np.float64)
        km.add_into(ref_sum.x, xb, corr.x)
        h4 = np.empty(shape)
        assert r3 == ref_sum.residual_store(bc, h4)
        np.testing.assert_array_equal(h3, h4)
    # The loose warm update's store: bitwise the fused sum with a zero correction; with the
    # restriction, the same h and the same coarse right-hand side as the defect pass.
    zero = base.twin()
    h5, h6, h7 = (np.full(shape, np.nan) for _ in range(3))
    r5 = km.residual_store(base.x, base.m, bc, 1 / s**2, h5)
    assert r5 == km.sum_residual_store(base.x, zero.x, base.m, bc, 1 / s**2, h6)
    np.testing.assert_array_equal(h5, h6)
    rc_defect = coarse.b.copy()
    km.defect_par(base.x, base.m, bc, 1 / s**2, corr.b, rc_defect)
    rc = np.full_like(coarse.b, np.nan)
    rc[[0, -1]] = rc[:, [0, -1]] = rc[:, :, [0, -1]] = 0.0
    rc_defect[[0, -1]] = rc_defect[:, [0, -1]] = rc_defect[:, :, [0, -1]] = 0.0
    r7 = km.residual_store_restrict(base.x, base.m, bc, 1 / s**2, h7, rc)
    np.testing.assert_array_equal(h7, h5)
    np.testing.assert_array_equal(rc, rc_defect)
    assert r7 == pytest.approx(r5, rel=1e-12)
    # Assigning prolongation = zeroing + adding.
    coarse.x[...] = rng.normal(size=coarse.x.shape)
    coarse.ext = ex.build(coarse.m, coarse.th)
    a, b = base.twin(), base.twin()
    a.x[...] = np.where(a.m == 1, 5.0, 0.0).astype(np.float32)
    a.add_prolonged(coarse, assign=True)
    b.add_prolonged(coarse)
    np.testing.assert_array_equal(a.x, b.x)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(st.integers(2, 13), st.integers(2, 13), st.integers(2, 13)),
    density=st.floats(0.4, 1.0),
    seed=st.integers(0, 2**31 - 1),
    tol=st.sampled_from([1e-3, 1e-6, 1e-9]),
)
def test_property_mixed_matches_direct(shape, density, seed, tol):
    rng = np.random.default_rng(seed)
    free = rng.random(shape) < density
    free.flat[rng.integers(free.size)] = True
    out = solve(free, 0.05, tol=tol)
    assert out.converged and out.residual <= tol
    assert out.residual == pytest.approx(residual_rel(out.h, free, 0.05, -1.0), rel=1e-8,
                                         abs=1e-15)
    assert np.all(out.h[~free] == 0.0) and np.all(out.h[free] > 0.0)
    ref = direct_solve(free, 0.05)
    # ||h - h*||_2 <= ||r||_2 / lambda_min, and a sub-domain's lambda_min is at least the box's.
    lam = sum(4.0 / 0.05**2 * np.sin(np.pi / (2 * (n + 1))) ** 2 for n in shape)
    bound = out.residual * np.sqrt(free.sum()) / lam
    assert np.linalg.norm(out.h - ref) <= 1.01 * bound + 1e-14


@pytest.mark.parametrize("shape", [(7, 6, 5), (13, 9, 11)])
def test_sparse_extrapolation_is_the_dense_kernel(shape):
    """The precomputed boundary gather writes bitwise what the dense scan writes."""
    from psf_gym.poisson import _coarsen as co
    from psf_gym.poisson import _extrap as ex

    rng = np.random.default_rng(sum(shape))
    padded = tuple(n + 2 for n in shape)
    m = np.zeros(padded, np.uint8)
    m[1:-1, 1:-1, 1:-1] = rng.random(shape) < 0.7
    th = rng.uniform(0.5, 2.0, size=(6, *padded))
    x = np.where(m == 1, rng.normal(size=padded), 0.0)
    dense = x.copy()
    co.extrapolate_into_blocked_ser(dense, m, th)
    sparse = x.copy()
    ext = ex.build(m, th)
    ex.apply(sparse, ext)
    np.testing.assert_array_equal(sparse, dense)
    assert np.all(sparse[m == 1] == x[m == 1])  # free cells untouched
    # Every blocked cell with a free face neighbour is listed once.
    nb = sum(np.roll(m, s, axis=a) for a in range(3) for s in (-1, 1))
    assert len(ext.dst) == len(set(ext.dst.tolist()))
    inner = np.zeros(padded, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    listed = np.zeros(m.size, bool)
    listed[ext.dst] = True
    expect = (m == 0) & (nb > 0)
    np.testing.assert_array_equal(listed.reshape(padded)[inner], expect[inner])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), steps=st.integers(1, 4))
def test_kept_extrapolation_follows_mask_and_theta_changes(seed, steps):
    """Updated at the changed cells only, the kept lists hold the fresh build's entries (in
    some order) and write bitwise what the dense scan writes; full arrays report it."""
    from psf_gym.poisson import _coarsen as co
    from psf_gym.poisson import _extrap as ex

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(3, 12, 3))
    padded = tuple(n + 2 for n in shape)
    m = np.zeros(padded, np.uint8)
    m[1:-1, 1:-1, 1:-1] = rng.random(shape) < 0.7
    th = rng.uniform(0.5, 2.0, size=(6, *padded))
    kept = ex.KeptExtrapolation.build(m, th)
    for _ in range(steps):
        cells = np.argwhere(rng.random(shape) < rng.uniform(0.02, 0.3))
        sel = tuple((cells + 1).T)
        m[sel] = rng.random(len(cells)) < 0.5
        th[(slice(None), *sel)] = rng.uniform(0.5, 2.0, size=(6, len(cells)))
        if not kept.update(m, th, cells):
            kept = ex.KeptExtrapolation.build(m, th)  # (what _patch does with full arrays)
        fresh = ex.build(m, th)
        order = np.argsort(kept.dst)
        for a, b in zip(kept, fresh, strict=True):
            np.testing.assert_array_equal(np.asarray(a)[order], b)
        assert np.all(kept.slot[kept.dst] == np.arange(kept.n))
        assert np.count_nonzero(kept.slot >= 0) == kept.n
        x = np.where(m == 1, rng.normal(size=padded), 0.0)
        dense, sparse = x.copy(), x.copy()
        co.extrapolate_into_blocked_ser(dense, m, th)
        ex.apply(sparse, kept)
        np.testing.assert_array_equal(sparse, dense)


def test_kept_extrapolation_reports_full_arrays():
    from psf_gym.poisson import _extrap as ex

    m = np.zeros((22, 22, 22), np.uint8)
    m[10, 10, 10] = 1  # one free cell: six listed neighbours, room for 2 * 6 + 256
    th = np.ones((6, 22, 22, 22))
    kept = ex.KeptExtrapolation.build(m, th)
    assert kept.n == 6
    i, j, k = np.indices((20, 20, 20))
    m[1:-1, 1:-1, 1:-1] = (i + j + k) % 2  # a checkerboard: every blocked cell is listed
    assert not kept.update(m, th, np.argwhere(np.ones((20, 20, 20), bool)))


def test_parallel_kernels_agree_with_serial():
    """2 threads (parallel sweeps, prange reductions) vs 1: same iteration, same answer."""
    import numba

    from psf_gym.poisson import get_threads, set_threads
    from psf_gym.poisson._threads import thread_mode

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has a single thread")
    free, s = scene(40)  # >= 32^3 cells: the finest level uses the parallel kernels
    free1, _ = scene(40, offset=0.5 / 40)
    old = thread_mode()
    outs = []
    try:
        for n in (1, 2):
            set_threads(n)
            assert get_threads() == n
            cold = solve(free, s, tol=1e-9)
            outs.append((cold, solve(free1, s, tol=1e-6, initial=cold.h)))
    finally:
        set_threads(old)
    for a, b in zip(*outs, strict=True):
        assert a.converged and b.converged and a.iterations == b.iterations
        np.testing.assert_allclose(a.h, b.h, rtol=0, atol=1e-10 * b.h.max())
        assert a.residual == pytest.approx(b.residual, rel=1e-6)


@pytest.mark.parametrize("forcing", ["const", "array"])
def test_float32_coarse_levels_change_nothing_but_rounding(forcing, monkeypatch):
    """Coarse levels only carry corrections: float32 there gives the float64-coarse iteration."""
    from psf_gym.poisson import hierarchy, level
    from psf_gym.poisson._problem import validate

    free, s = scene(30)
    f = -1.0 if forcing == "const" else -1.0 - np.random.default_rng(1).random(free.shape)
    outs = {}
    for dt in (np.float32, np.float64):
        monkeypatch.setattr(level, "COARSE_DTYPE", dt)
        hier = hierarchy.Hierarchy(free.shape)  # fresh: the dtype is fixed at construction
        assert all(lev.x.dtype == dt for lev in hier._all[1:])
        outs[dt] = multigrid.solve_multigrid(validate(free, s, f, None, 1e-9, None), hier=hier)
    (h32, r32, it32, ok32), (h64, r64, it64, ok64) = outs[np.float32], outs[np.float64]
    assert r64 <= 1e-9
    assert ok32 and ok64 and it32 == it64
    assert r32 == pytest.approx(residual_rel(h32, free, s, f), rel=1e-8)
    np.testing.assert_allclose(h32, h64, rtol=0, atol=1e-8 * h64.max())
