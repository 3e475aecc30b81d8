"""A warm solve from an earlier solve's PoissonResult: the loose update continues from its own
float32 iterate (no load of ``h``) and from its last restriction, patched around the changed
cells; without the restriction, bitwise the answer of the array warm start."""

from __future__ import annotations

import numpy as np
import pytest
from test_poisson import scene

from psf_gym.poisson import _warm_start, mixed, solve
from psf_gym.poisson.hierarchy import invalidate_cache

N = 48
LOOSE_TOL = 3.0 * mixed.SWITCH_REL


def _masks(steps: int) -> list[np.ndarray]:
    # The sphere moves 0.2 cells per step: a few hundred changed cells, as in the moving scene.
    return [scene(N, offset=0.2 * k / N)[0] for k in range(steps)]


@pytest.fixture(autouse=True)
def fixed_threads(monkeypatch):
    """One thread count for the chains a test compares bit for bit: residual norms are sums
    over parallel chunks, whose last bits depend on it (the "auto" mode may switch when the
    machine's load changes between two chains)."""
    from psf_gym.poisson import _threads

    monkeypatch.setattr(_threads, "_mode", _threads.get_threads())


@pytest.fixture
def resumed(monkeypatch) -> list[int]:
    """Changed-cell counts of every warm solve that carried its iterate over."""
    calls = []
    real = _warm_start.resume_changed
    monkeypatch.setattr(_warm_start, "resume_changed",
                        lambda x, m, idx, count, out: calls.append(count) or real(x, m, idx,
                                                                                   count, out))
    invalidate_cache()
    return calls


def _chain(masks, s, tol, as_result: bool, between=None):
    out = solve(masks[0], s, tol=1e-6)
    results = []
    for free in masks[1:]:
        out = solve(free, s, tol=tol, initial=out if as_result else out.h.copy())
        results.append(out)
        if between is not None:
            between()
    return results


def _assert_same(a, b):
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ra.h, rb.h)
        assert (ra.residual, ra.iterations, ra.converged) == (rb.residual, rb.iterations,
                                                              rb.converged)


def test_resuming_from_a_result_is_bitwise_the_array_warm_start(resumed, monkeypatch):
    s = 1.0 / N
    masks = _masks(6)
    ref = _chain(masks, s, LOOSE_TOL, as_result=False)
    assert resumed == []
    monkeypatch.setattr(mixed, "CARRY_RESTRICTION", False)
    out = _chain(masks, s, LOOSE_TOL, as_result=True)
    _assert_same(out, ref)
    # Every warm step but the first (a cold solve keeps no float32 iterate) carried it over,
    # and each of them had cells to carry.
    assert len(resumed) == len(masks) - 2 and min(resumed) > 0
    for r, free in zip(out, masks[1:], strict=True):
        assert r.converged and np.all(r.h[~free] == 0.0) and np.all(r.h[free] > 0.0)
    # The patched hierarchy kept its free-cell count from the changed cells alone.
    from psf_gym.poisson.hierarchy import get_hierarchy

    assert get_hierarchy((N, N, N)).levels[0].nfree == np.count_nonzero(masks[-1])


def test_another_solve_in_between_drops_the_kept_iterate(resumed):
    s = 1.0 / N
    masks = _masks(4)
    other = scene(N, offset=0.3)[0]
    ref = _chain(masks, s, LOOSE_TOL, as_result=False)
    # A solve of the same shape between the steps overwrites the cached iterate: each step
    # then loads its initial instead, with the same answers.
    out = _chain(masks, s, LOOSE_TOL, as_result=True, between=lambda: solve(other, s, tol=1e-3))
    assert resumed == []
    _assert_same(out, ref)


@pytest.mark.parametrize("warm", [False, True])
def test_a_solve_of_a_nearby_mask_in_between_drops_the_kept_iterate(resumed, warm):
    # Even one whose mask differs from the next step's in a few cells only: it overwrote the
    # iterate, and nothing of it may be carried over.
    s = 1.0 / N
    masks = _masks(4)
    ref = _chain(masks, s, LOOSE_TOL, as_result=False)
    near = masks[2].copy()
    near[N // 2, N // 2, 1:3] = ~near[N // 2, N // 2, 1:3]

    def between():
        solve(near, s, tol=LOOSE_TOL, initial=ref[0].h.copy() if warm else None)

    out = _chain(masks, s, LOOSE_TOL, as_result=True, between=between)
    assert resumed == []
    _assert_same(out, ref)


def test_a_tight_tolerance_or_another_backend_reads_the_result_h(resumed):
    s = 1.0 / N
    masks = _masks(3)
    _assert_same(_chain(masks, s, 1e-4, as_result=True), _chain(masks, s, 1e-4, as_result=False))
    assert resumed == []
    first = solve(masks[0], s, tol=1e-6)
    for method in ("sor", "torch"):
        a = solve(masks[1], s, tol=1e-4, initial=first, method=method)
        b = solve(masks[1], s, tol=1e-4, initial=first.h, method=method)
        np.testing.assert_array_equal(a.h, b.h)
        assert a.iterations == b.iterations


def test_resume_after_an_unchanged_mask_and_after_invalidation(resumed):
    s = 1.0 / N
    masks = _masks(3)
    cold = solve(masks[0], s, tol=1e-6)
    first = solve(masks[1], s, tol=LOOSE_TOL, initial=cold)
    # Same mask again: nothing to carry (0 changed cells), the answer is the array path's.
    again = solve(masks[1], s, tol=LOOSE_TOL, initial=first)
    assert resumed == [0]
    ref = solve(masks[1], s, tol=LOOSE_TOL, initial=first.h.copy())
    np.testing.assert_array_equal(again.h, ref.h)
    # invalidate_cache forgets the iterate too.
    solve(masks[2], s, tol=LOOSE_TOL, initial=cold)
    invalidate_cache()
    solve(masks[1], s, tol=LOOSE_TOL, initial=first)
    assert resumed == [0]


def test_pipeline_warm_builds_carry_the_iterate_over(resumed):
    from psf_gym.geometry import Box, Sphere
    from psf_gym.grid import VoxelGrid
    from psf_gym.pipeline import PSFPipeline

    grid = VoxelGrid((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (40, 40, 40))
    pipe = PSFPipeline(grid, 0.05, warm_tol=LOOSE_TOL)
    table = Box((0.0, 0.0, 0.1), (0.9, 0.9, 0.05))
    masks, sols = [], []
    for k in range(5):
        pipe.build_from_shapes([table, Sphere((0.3 - 0.01 * k, 0.0, 1.0), 0.3)], t=0.1 * k)
        masks.append(pipe.free.copy())
        sols.append(pipe.solution)
    assert len(resumed) == 3  # every warm build but the first after the cold one
    ref = _chain(masks, grid.spacing, LOOSE_TOL, as_result=False)
    for a, r in zip(sols[1:], ref, strict=True):
        np.testing.assert_allclose(a, r.h, rtol=0, atol=1e-6 * r.h.max())


def test_the_carried_restriction_is_the_full_restriction_of_the_new_residual(resumed,
                                                                            monkeypatch):
    """Patched around the changed cells, level 1 holds bitwise what restricting the whole new
    residual writes; the answers match the array warm start's to rounding, in as many cycles."""
    from psf_gym.poisson import _local_restrict as lr
    from psf_gym.poisson import _split_mixed as km

    checked = []
    real = lr.restrict_changed

    def spy(x, m, bc, inv_s2, idx, count, radius, rc, span, rows):
        done = real(x, m, bc, inv_s2, idx, count, radius, rc, span, rows)
        full = np.zeros_like(rc)
        km.residual_store_restrict(x, m, bc, inv_s2, np.empty((N, N, N)), full)
        inner = (slice(1, -1),) * 3
        np.testing.assert_array_equal(rc[inner], full[inner])
        checked.append(done)
        return done

    monkeypatch.setattr(lr, "restrict_changed", spy)
    s = 1.0 / N
    masks = _masks(6)
    ref = _chain(masks, s, LOOSE_TOL, as_result=False)
    out = _chain(masks, s, LOOSE_TOL, as_result=True)
    # Every warm step after the first one carried both over, each recomputing a part of
    # level 1 only.
    assert len(checked) == len(masks) - 2 and 0 < max(checked) < (N // 2) ** 3 // 2
    for a, b in zip(out, ref, strict=True):
        assert a.converged and a.iterations == b.iterations
        assert a.residual == pytest.approx(b.residual, rel=1e-3)
        np.testing.assert_allclose(a.h, b.h, rtol=0, atol=1e-6 * b.h.max())
