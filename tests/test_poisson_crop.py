"""Multigrid on the free cells' bounding box (psf_gym.poisson._crop): the same discrete problem
as the whole grid, so a scene embedded in a blocked margin solves bit for bit as the scene
alone, warm chains included; the box, its reuse and the errors it must still raise."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_poisson import direct_solve, residual_rel, scene

from psf_gym.errors import InvalidInputError
from psf_gym.poisson import _crop, _warm_start, mixed, solve
from psf_gym.poisson.hierarchy import invalidate_cache

N = 24
MARGIN = 8  # a multiple of _crop.ALIGN: the box is then exactly the embedded scene
LOOSE_TOL = 3.0 * mixed.SWITCH_REL


@pytest.fixture(autouse=True)
def fixed_threads(monkeypatch):
    """One thread count for chains compared bit for bit (residual norms are sums over
    parallel chunks, whose last bits depend on it)."""
    from psf_gym.poisson import _threads

    monkeypatch.setattr(_threads, "_mode", _threads.get_threads())
    invalidate_cache()


def _embed(a: np.ndarray, margin: int = MARGIN, fill=False) -> np.ndarray:
    out = np.full(tuple(n + 2 * margin for n in a.shape), fill, dtype=a.dtype)
    out[(slice(margin, -margin),) * 3] = a
    return out


INNER = (slice(MARGIN, -MARGIN),) * 3


@settings(max_examples=60, deadline=None)
@given(shape=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 13)),
       rate=st.floats(0.0, 0.3), seed=st.integers(0, 2**31 - 1))
def test_free_extent_is_the_bounding_box_of_the_true_cells(shape, rate, seed):
    rng = np.random.default_rng(seed)
    free = rng.random(shape) < rate
    got = _crop.free_extent(free)
    cells = np.argwhere(free)
    if cells.size == 0:
        assert got is None
        return
    np.testing.assert_array_equal(got[0], cells.min(axis=0))
    np.testing.assert_array_equal(got[1], cells.max(axis=0) + 1)


def test_embedded_scene_solves_bit_for_bit_as_the_scene_alone():
    free, s = scene(N)
    big = _embed(free)
    for kwargs in ({}, {"tol": 1e-9}, {"forcing": -2.5}):
        ref = solve(free, s, **kwargs)
        out = solve(big, s, **kwargs)
        np.testing.assert_array_equal(out.h[INNER], ref.h)
        assert not out.h[~big].any() and out.h.shape == big.shape
        assert (out.residual, out.iterations, out.converged) == (
            ref.residual, ref.iterations, ref.converged)
    # A forcing array and a warm-start array are cropped with the mask.
    rng = np.random.default_rng(0)
    f = -1.0 - rng.random(free.shape)
    init = rng.random(free.shape)
    ref = solve(free, s, forcing=f, initial=init, tol=1e-8)
    out = solve(big, s, forcing=_embed(f, fill=7.0), initial=_embed(init, fill=3.0), tol=1e-8)
    np.testing.assert_array_equal(out.h[INNER], ref.h)
    assert (out.residual, out.iterations) == (ref.residual, ref.iterations)
    assert residual_rel(out.h, big, s, _embed(f, fill=7.0)) == pytest.approx(out.residual,
                                                                                rel=1e-6)


def test_embedded_warm_chain_carries_its_iterate_bit_for_bit(monkeypatch):
    resumed = []
    real = _warm_start.resume_changed
    monkeypatch.setattr(_warm_start, "resume_changed",
                        lambda x, m, idx, count, out: resumed.append(count) or real(
                            x, m, idx, count, out))
    s = 1.0 / N
    masks = [scene(N, offset=0.2 * k / N)[0] for k in range(5)]

    def chain(ms):
        out = solve(ms[0], s, tol=1e-6)
        results = []
        for free in ms[1:]:
            out = solve(free, s, tol=LOOSE_TOL, initial=out)
            results.append(out)
        return results

    ref = chain(masks)
    n_ref = len(resumed)
    out = chain([_embed(m) for m in masks])
    assert n_ref == len(masks) - 2 and len(resumed) == 2 * n_ref  # carried over both times
    for a, b in zip(out, ref, strict=True):
        np.testing.assert_array_equal(a.h[INNER], b.h)
        assert (a.residual, a.iterations, a.converged) == (b.residual, b.iterations,
                                                           b.converged)


def test_cropped_solve_matches_the_whole_grid_solve(monkeypatch):
    """A free set that is no multiple-of-ALIGN box: the cropped problem has blocked cells of
    the whole grid inside it; the answer is the same discrete solution."""
    rng = np.random.default_rng(3)
    free = np.zeros((30, 27, 33), dtype=bool)
    free[5:21, 3:25, 9:30] = rng.random((16, 22, 21)) < 0.9
    assert _crop.choose_box(free.shape, *_crop.free_extent(free)) is not None
    s = 0.05
    out = solve(free, s, tol=1e-10)
    monkeypatch.setattr(_crop, "ENABLED", False)
    whole = solve(free, s, tol=1e-10)
    ref = direct_solve(free, s)
    assert out.converged and whole.converged
    assert not out.h[~free].any()
    np.testing.assert_allclose(out.h, ref, rtol=0, atol=1e-8 * ref.max())
    np.testing.assert_allclose(out.h, whole.h, rtol=0, atol=1e-8 * ref.max())
    assert residual_rel(out.h, free, s, -1.0) == pytest.approx(out.residual, rel=1e-4)


def test_box_alignment_reuse_and_whole_grid_fallback(monkeypatch):
    shape = (100, 100, 100)
    monkeypatch.setattr(_crop, "_STATE", _crop._State())
    box = _crop.choose_box(shape, np.array([9, 8, 10]), np.array([91, 92, 90]))
    assert box == ((8, 8, 8), (92, 92, 92))
    # Still inside and not much smaller: the kept box (and the cached hierarchy) stays.
    assert _crop.choose_box(shape, np.array([12, 9, 11]), np.array([90, 88, 91])) == box
    # A free cell outside it: a fresh box.
    assert _crop.choose_box(shape, np.array([7, 9, 11]), np.array([90, 88, 91])) == (
        (4, 8, 8), (92, 88, 92))
    # Much smaller than the kept box: a fresh box.
    assert _crop.choose_box(shape, np.array([40, 40, 40]), np.array([60, 60, 60])) == (
        (40, 40, 40), (60, 60, 60))
    # Nearly the whole grid: no crop, and nothing kept.
    assert _crop.choose_box(shape, np.array([1, 1, 1]), np.array([99, 99, 99])) is None
    assert shape not in _crop._STATE.boxes


def test_non_finite_warm_start_outside_the_box_is_still_an_error():
    free, s = scene(N)
    big = _embed(free)
    ref = solve(big, s)
    for where in ((0, 0, 0), (MARGIN + 5,) * 3):
        init = ref.h.copy()
        init[where] = np.nan
        with pytest.raises(InvalidInputError, match="non-finite"):
            solve(big, s, initial=init, tol=LOOSE_TOL)
    # Blocked cells' values are ignored wherever they are.
    init = ref.h.copy()
    init[0, 0, 0] = 5.0
    out = solve(big, s, initial=init, tol=1e-6)
    assert out.converged and out.h[0, 0, 0] == 0.0


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shape=st.tuples(st.integers(4, 14), st.integers(4, 14), st.integers(4, 14)),
       seed=st.integers(0, 2**31 - 1))
def test_property_random_boxes_solve_the_whole_grid_problem(shape, seed):
    rng = np.random.default_rng(seed)
    lo = rng.integers(0, [n // 2 for n in shape])
    hi = [int(rng.integers(a + 1, n + 1)) for a, n in zip(lo, shape, strict=True)]
    free = np.zeros(shape, dtype=bool)
    sub = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    free[sub] = rng.random(free[sub].shape) < 0.85
    if not free.any():
        free[tuple(lo)] = True
    out = solve(free, 0.02, tol=1e-9)
    assert np.all(np.isfinite(out.h)) and not out.h[~free].any() and np.all(out.h >= 0.0)
    if out.converged:
        assert residual_rel(out.h, free, 0.02, -1.0) <= 1.01e-9
        ref = direct_solve(free, 0.02)
        assert np.max(np.abs(out.h - ref)) <= 1e-6 * np.max(ref)
