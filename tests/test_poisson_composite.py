"""Tests of the composite warm update and of the patched hierarchy (issue #2)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_poisson import residual_rel, two_spheres

from psf_gym.poisson import solve

SUPPRESS = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
"""(The autouse fixture below only sets a module flag: no per-example state to reset.)"""


def _box_scene(n, centres, half=3):
    """Grid with blocked border and cubes of half-width ``half`` cells at ``centres``."""
    free = np.ones((n, n, n), dtype=bool)
    free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = False
    for c in centres:
        lo = np.maximum(np.asarray(c) - half, 0)
        free[lo[0]:c[0] + half, lo[1]:c[1] + half, lo[2]:c[2] + half] = False
    return free


@pytest.fixture(autouse=True)
def composite_on(monkeypatch):
    """These tests exercise the composite update whatever its default."""
    from psf_gym.poisson import composite

    monkeypatch.setattr(composite, "ENABLED", True)


@pytest.fixture
def composite_spy(record_calls):
    """Records every outcome of the composite update (None = it did not apply)."""
    from psf_gym.poisson import composite

    return record_calls(composite, "try_composite")


def _levels_equal(a, b):
    assert len(a.levels) == len(b.levels)
    a.build_lists()  # (deferred lists: built from the current masks and θ, compared below)
    b.build_lists()
    for la, lb in zip(a.levels[1:], b.levels[1:], strict=True):
        assert la.nfree == lb.nfree
        np.testing.assert_array_equal(la.m, lb.m)
        free = la.m.astype(bool)
        np.testing.assert_array_equal(la.d[free], lb.d[free])
        np.testing.assert_array_equal(la.dinv[free], lb.dinv[free])
        for d, (axis, step) in enumerate((a_, s_) for a_ in range(3) for s_ in (-1, 1)):
            # θ of face d is read only where the face neighbour is blocked
            nb = np.roll(la.m, -step, axis=axis).astype(bool)
            read = free & ~nb
            np.testing.assert_array_equal(la.th[d][read], lb.th[d][read])
        # (Patched extrapolation lists keep their entries in no fixed order: compare by cell.)
        for fa, fb in zip((*_by_cell(la.ext), *la.fold), (*_by_cell(lb.ext), *lb.fold),
                          strict=True):
            np.testing.assert_array_equal(fa, fb)


def _by_cell(ext):
    order = np.argsort(np.asarray(ext.dst), kind="stable")
    return [np.asarray(a)[order] for a in ext]


def _random_cubes(rng, n, count):
    free = np.ones((n, n, n), dtype=bool)
    for _ in range(count):
        lo = rng.integers(0, n - 2, size=3)
        w = rng.integers(1, 4, size=3)
        free[tuple(slice(a, a + b) for a, b in zip(lo, w, strict=True))] = False
    return free


@settings(max_examples=12, deadline=None, suppress_health_check=SUPPRESS)
@given(n=st.integers(12, 26), seed=st.integers(0, 10_000), moves=st.integers(1, 3))
def test_patched_hierarchy_equals_rebuild(n, seed, moves):
    from psf_gym.poisson import _warm as wk
    from psf_gym.poisson import hierarchy
    from psf_gym.poisson.hierarchy import Hierarchy

    rng = np.random.default_rng(seed)
    free = _random_cubes(rng, n, 3)
    patched = Hierarchy(free.shape)
    patched.build(free, 0.1)
    full = len(patched.levels) == len(patched._all)  # else the patch falls back to a rebuild
    for _ in range(moves):  # several patches between builds, then one build
        new = free & _random_cubes(rng, n, 1) | (~free & (rng.random(free.shape) < 0.3))
        idx = np.empty((new.size, 3), dtype=np.int64)
        count = int(wk.diff_mask(new, free, idx))
        patched.patch(new, idx, count)
        free = new
    used = full and patched._pending is not None
    saved = hierarchy.PATCH_MAX_CELLS
    hierarchy.PATCH_MAX_CELLS = 1.0  # patch whatever the size of the change
    try:
        patched.build(free, 0.1)
    finally:
        hierarchy.PATCH_MAX_CELLS = saved
    fresh = Hierarchy(free.shape)
    fresh.build(free, 0.1)
    _levels_equal(patched, fresh)
    if n >= 20:
        assert used  # the scenes keep every level: the patch path itself is what is checked


@settings(max_examples=10, deadline=None, suppress_health_check=SUPPRESS)
@given(n=st.integers(30, 44), seed=st.integers(0, 10_000), k=st.integers(2, 5))
def test_patch_of_cubes_moved_apart_equals_rebuild(n, seed, k):
    """Cubes far apart each moved by one cell (an articulated obstacle: few changed cells in
    one large box around them): the cell-list patch, every level, bit for bit."""
    from psf_gym.poisson import _warm as wk
    from psf_gym.poisson import hierarchy
    from psf_gym.poisson.hierarchy import Hierarchy

    rng = np.random.default_rng(seed)
    centres = rng.integers(3, n - 3, size=(k, 3))
    half = rng.integers(1, 4, size=(k, 3))
    step = np.zeros((k, 3), dtype=np.int64)
    step[np.arange(k), rng.integers(0, 3, k)] = rng.choice([-1, 1], k)

    def cubes(at):
        free = np.ones((n, n, n), dtype=bool)  # open borders: no coarse level is dropped
        for c, w in zip(at, half, strict=True):
            lo, hi = np.maximum(c - w, 0), np.minimum(c + w, n)
            free[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = False
        return free

    free, new = cubes(centres), cubes(centres + step)
    patched = Hierarchy(free.shape)
    patched.build(free, 0.1)
    every_level = len(patched.levels) == len(patched._all)  # (else it rebuilds anyway)
    idx = np.empty((new.size, 3), dtype=np.int64)
    count = int(wk.diff_mask(new, free, idx))
    patched.patch(new, idx, count)
    # (Above hierarchy.PATCH_MAX_CELLS of the grid the build rebuilds without trying.)
    tries = every_level and count <= hierarchy.PATCH_MAX_CELLS * new.size
    took = []
    real = hierarchy.patch_levels
    hierarchy.patch_levels = lambda lv, c: took.append(real(lv, c)) or took[-1]
    try:
        patched.build(new, 0.1)
    finally:
        hierarchy.patch_levels = real
    fresh = Hierarchy(new.shape)
    fresh.build(new, 0.1)
    # Patched, not rebuilt, unless the move empties a coarse level (a 3³ level's one free
    # cell, say: n=33, seed=3046, k=4), which the patch leaves to a rebuild.
    assert took == ([len(fresh.levels) == len(fresh._all)] if tries else [])
    _levels_equal(patched, fresh)


def test_patch_rebuilds_when_a_level_would_empty():
    from psf_gym.poisson import _warm as wk
    from psf_gym.poisson.hierarchy import Hierarchy

    free = np.zeros((16, 16, 16), dtype=bool)
    free[4:12, 4:12, 4:12] = True
    hier = Hierarchy(free.shape)
    hier.build(free, 0.1)
    new = free.copy()
    new[4:12, 4:12, 7] = False  # no 2x2x2 block is free any more on level 2
    idx = np.empty((new.size, 3), dtype=np.int64)
    hier.patch(new, idx, int(wk.diff_mask(new, free, idx)))
    hier.build(new, 0.1)
    fresh = Hierarchy(new.shape)
    fresh.build(new, 0.1)
    _levels_equal(hier, fresh)


def test_aligned_boxes_cover_align_and_separate():
    from psf_gym.poisson.composite import aligned_boxes

    shape = (41, 50, 30)
    idx = np.array([[5, 5, 5], [6, 7, 5], [30, 40, 20], [40, 49, 29]])
    boxes = aligned_boxes(idx, shape, margin=3)
    assert np.all(boxes[:, :3] % 2 == 0)
    assert np.all((boxes[:, 3:] % 2 == 0) | (boxes[:, 3:] == shape))
    for c in idx:
        assert any(np.all(b[:3] <= np.maximum(c - 3, 0))
                   and np.all(np.minimum(c + 4, shape) <= b[3:]) for b in boxes)
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            gap = np.maximum(boxes[b, :3] - boxes[a, 3:], boxes[a, :3] - boxes[b, 3:])
            assert np.max(gap) >= 2
    assert len(aligned_boxes(np.zeros((0, 3), dtype=np.int64), shape)) == 0


def test_assembled_field_and_residual_match_numpy():
    from psf_gym.poisson import _composite as kc
    from psf_gym.poisson import _stencil as stn

    rng = np.random.default_rng(3)
    n = (13, 10, 9)
    free = rng.random(n) > 0.2
    m = np.zeros(tuple(v + 2 for v in n), dtype=np.uint8)
    m[1:-1, 1:-1, 1:-1] = free
    src = rng.normal(size=n)
    ec = rng.normal(size=tuple((v + 1) // 2 + 2 for v in n))
    boxes = np.array([[2, 0, 4, 6, 4, 9], [8, 6, 0, 13, 10, 3]], dtype=np.int64)
    sizes = [tuple(b[3:] - b[:3] + 2) for b in boxes]
    offs = np.array([0, np.prod(sizes[0])], dtype=np.int64)
    buf = rng.normal(size=int(sum(np.prod(s) for s in sizes)))
    spacing, bc, lo = 0.1, -1.0, 0.0
    # reference: clamp(src) + P ec on free cells (the natural prolongation kernel), windows
    # overriding their boxes, clamped, 0 on blocked cells
    x = np.zeros_like(m, dtype=float)
    x[1:-1, 1:-1, 1:-1] = np.where(free, np.maximum(src, lo), 0.0)
    stn.prolong_add_ser(x, m, ec)
    ref = np.maximum(x[1:-1, 1:-1, 1:-1], lo)
    for b, o, s in zip(boxes, offs, sizes, strict=True):
        w = buf[o:o + np.prod(s)].reshape(s)[1:-1, 1:-1, 1:-1]
        ref[b[0]:b[3], b[1]:b[4], b[2]:b[5]] = np.maximum(w, lo)
    ref[~free] = 0.0
    for chunks in (1, 3, 13):
        h = np.empty(n)
        r2, bad = kc.assemble_residual(src, m, ec, buf, boxes, offs, bc, 1.0 / spacing**2, lo,
                                       h, chunks)
        np.testing.assert_allclose(h, ref, rtol=1e-14, atol=1e-14)
        assert bad == 0
        rel = np.sqrt(r2) / np.sqrt(free.sum())
        assert rel == pytest.approx(residual_rel(h, free, spacing, bc), rel=1e-12)
    src[1, 1, 1] = src[12, 9, 8] = np.nan  # counted once each, free or not, any chunking
    for chunks in (1, 4):
        assert kc.assemble_residual(src, m, ec, buf, boxes, offs, bc, 1.0, lo, h, chunks)[1] == 2


def check_honest(out, free, s, tol, ref=None):
    assert np.all(out.h[~free] == 0.0) and np.all(out.h >= 0.0)
    assert np.all(np.isfinite(out.h))
    rel = residual_rel(out.h, free, s, -1.0)
    assert out.residual == pytest.approx(rel, rel=1e-6, abs=1e-14)
    assert out.converged and rel <= tol
    if ref is not None:
        assert np.max(np.abs(out.h - ref)) <= 1e-3 * np.max(ref)


def test_composite_update_after_a_move(composite_spy):
    free0, s = two_spheres(n=32)
    free1, _ = two_spheres(n=32, shift=0.5 / 32)
    prev = solve(free0, s, tol=1e-8)
    ref = solve(free1, s, tol=1e-10).h
    for tol in (1e-4, 1e-6):
        solve(free0, s, initial=prev.h, tol=1e-8)  # cached mask = free0
        composite_spy.clear()
        out = solve(free1, s, initial=prev.h, tol=tol)
        check_honest(out, free1, s, tol, ref)
        comp = composite_spy[0]
        assert len(composite_spy) == 1 and comp is not None and comp.windows >= 1
        assert comp.iterations >= 1 and comp.residual < 0.1  # it did move towards the answer
        assert out.iterations >= comp.iterations
        if comp.done:
            assert out.iterations == comp.iterations and out.residual == comp.residual


def test_composite_without_change_is_one_exact_pass(composite_spy):
    free0, s = two_spheres(n=32)
    prev = solve(free0, s, tol=1e-8)
    composite_spy.clear()
    out = solve(free0, s, initial=prev.h, tol=1e-6)
    comp = composite_spy[0]
    assert comp is not None and comp.done and comp.windows == 0 and comp.iterations == 0
    assert out.iterations == 0
    np.testing.assert_array_equal(out.h, prev.h)
    assert out.residual == pytest.approx(residual_rel(prev.h, free0, s, -1.0), rel=1e-9)


def test_composite_falls_back_honestly_for_an_unconverged_start(composite_spy):
    free0, s = two_spheres(n=32)
    free1, _ = two_spheres(n=32, shift=0.5 / 32)
    solve(free0, s, tol=1e-8)
    composite_spy.clear()
    out = solve(free1, s, initial=np.zeros(free1.shape), tol=1e-6)
    assert composite_spy and composite_spy[0] is not None and not composite_spy[0].done
    assert composite_spy[0].residual > 1e-6
    check_honest(out, free1, s, 1e-6, solve(free1, s, tol=1e-10).h)


@settings(max_examples=8, deadline=None, suppress_health_check=SUPPRESS)
@given(seed=st.integers(0, 10_000), tol=st.sampled_from([1e-4, 1e-6]))
def test_property_composite_random_moves(seed, tol):
    from psf_gym.poisson import composite

    rng = np.random.default_rng(seed)
    n = 28
    s = 1.0 / n
    centres = rng.integers(6, n - 6, size=(2, 3))
    free0 = _box_scene(n, centres, half=2)
    h = solve(free0, s, tol=1e-8).h
    solve(free0, s, initial=h, tol=1e-8)  # cached mask = free0
    saved = composite.MARGIN
    composite.MARGIN = 3  # small windows: the update applies on this small grid
    try:
        for _ in range(2):  # a sequence of moves: warm start = previous warm answer
            centres = centres + rng.integers(-1, 2, size=centres.shape)
            free1 = _box_scene(n, centres, half=2)
            out = solve(free1, s, initial=h, tol=tol)
            check_honest(out, free1, s, tol)
            h = out.h
    finally:
        composite.MARGIN = saved


def test_global_warm_path_patches_the_hierarchy(monkeypatch):
    from psf_gym.poisson import _patch, composite
    from psf_gym.poisson.hierarchy import Hierarchy, get_hierarchy

    monkeypatch.setattr(composite, "ENABLED", False)
    calls = []
    real = _patch.patch_levels
    monkeypatch.setattr("psf_gym.poisson.hierarchy.patch_levels",
                        lambda lv, bx: calls.append(len(bx)) or real(lv, bx))
    free0, s = two_spheres(n=32)
    free1, _ = two_spheres(n=32, shift=0.5 / 32)
    prev = solve(free0, s, tol=1e-8)
    out = solve(free1, s, initial=prev.h, tol=1e-6)
    check_honest(out, free1, s, 1e-6, solve(free1, s, tol=1e-10).h)
    fresh = Hierarchy(free1.shape)
    fresh.build(free1, s)
    hier = get_hierarchy(free1.shape)
    hier.build(free0, s)  # (the reference solve above rebuilt it: redo the warm step)
    solve(free1, s, initial=prev.h, tol=1e-6)
    assert calls  # the coarse levels were patched, not rebuilt
    _levels_equal(get_hierarchy(free1.shape), fresh)
