"""SafetyFunction: reproduction of polynomials, exact gradients, C¹ continuity, ∂h/∂t, bounds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psf_gym.errors import GridError, InvalidInputError, InvalidParameterError
from psf_gym.field import FieldQuery, SafetyFunction
from psf_gym.grid import VoxelGrid

GRID = VoxelGrid((-0.4, -0.3, 0.0), (0.4, 0.3, 0.5), (16, 12, 10))  # spacing 0.05


def _interior(rng, n, grid=GRID, pad=2.0):
    lo = grid.lower + pad * grid.spacing
    return rng.uniform(lo, grid.upper - pad * grid.spacing, (n, 3))


def _smooth_random(rng, grid=GRID):
    c = grid.points()
    h = rng.normal(size=grid.shape) * 0.1
    for _ in range(3):
        k = rng.normal(size=3) * 4
        h += np.sin(c @ k + rng.uniform(0, 6))
    return h


def test_reproduces_affine_exactly():
    rng = np.random.default_rng(0)
    a, b = 0.7, np.array([0.3, -1.2, 2.0])
    sf = SafetyFunction(GRID, a + GRID.points() @ b)
    y = _interior(rng, 500)
    val, grad = sf.evaluate(y)
    np.testing.assert_allclose(val, a + y @ b, atol=1e-13)
    np.testing.assert_allclose(grad, np.broadcast_to(b, grad.shape), atol=1e-12)


def test_quadratic_shift_is_s2_over_4_per_axis():
    rng = np.random.default_rng(1)
    k = np.array([1.5, -0.5, 2.0])
    quad = lambda p: (p**2) @ k + p @ [0.1, 0.2, 0.3] + 0.4  # noqa: E731
    sf = SafetyFunction(GRID, quad(GRID.points()))
    y = _interior(rng, 500)
    val, grad = sf.evaluate(y)
    np.testing.assert_allclose(val, quad(y) + k.sum() * GRID.spacing**2 / 4, atol=1e-12)
    np.testing.assert_allclose(grad, 2 * y * k + [0.1, 0.2, 0.3], atol=1e-11)


def test_ball_poisson_solution():
    # h = (R^2 - r^2)/6 solves Δh = -1 on the ball; interior values are shifted by -s^2/8.
    grid = VoxelGrid((-1, -1, -1), (1, 1, 1), (40, 40, 40))
    R, s = 0.9, grid.spacing
    r2 = np.sum(grid.points() ** 2, axis=-1)
    sf = SafetyFunction(grid, np.where(r2 < R**2, (R**2 - r2) / 6, 0.0))
    rng = np.random.default_rng(2)
    y = rng.normal(size=(2000, 3))
    y *= (rng.uniform(0, 1, 2000) ** (1 / 3) * (R - sf.footprint_radius - 1e-9)
          / np.linalg.norm(y, axis=1))[:, None]
    val, grad = sf.evaluate(y)
    np.testing.assert_allclose(val, (R**2 - np.sum(y**2, axis=1)) / 6 - s**2 / 8, atol=1e-13)
    np.testing.assert_allclose(grad, -y / 3, atol=1e-12)
    far = sf.evaluate(np.array([[0.0, 0.0, 0.97], [2.0, 3.0, -5.0]]))
    np.testing.assert_array_equal(far[0], 0.0)
    np.testing.assert_array_equal(far[1], 0.0)


def _fd_gradient(sf, y, eps=1e-6):
    g = np.empty_like(y)
    for a in range(3):
        e = np.zeros(3)
        e[a] = eps
        g[:, a] = (sf.evaluate(y + e)[0] - sf.evaluate(y - e)[0]) / (2 * eps)
    return g


def _on_faces(rng, n, grid=GRID):
    # Points whose coordinates sit on cell faces (half-integer continuous index).
    idx = rng.integers(-1, np.array(grid.shape) + 1, (n, 3)) + 0.5
    keep = rng.random((n, 3)) < 0.5
    idx = np.where(keep, idx, rng.uniform(-1, np.array(grid.shape), (n, 3)))
    return grid.index_to_world(idx)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    sf = SafetyFunction(GRID, _smooth_random(rng))
    # Generic points: the spline is a quadratic near them, so central differences are exact
    # up to rounding.
    y = rng.uniform(GRID.lower - 0.1, GRID.upper + 0.1, (400, 3))
    _, grad = sf.evaluate(y)
    np.testing.assert_allclose(grad, _fd_gradient(sf, y), atol=1e-7 * np.abs(grad).max())
    # Points on cell faces: the Hessian jumps there, so the central difference is off by at
    # most L * eps / 2 with L the gradient's Lipschitz constant.
    y, eps = _on_faces(rng, 400), 1e-7
    _, grad = sf.evaluate(y)
    fd = _fd_gradient(sf, y, eps)
    assert np.max(np.abs(grad - fd)) <= 0.5 * sf.hessian_bound() * eps + 1e-7


def test_gradient_is_continuous_across_faces():
    rng = np.random.default_rng(4)
    sf = SafetyFunction(GRID, _smooth_random(rng))
    y = _on_faces(rng, 500)
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1e-9
        (v0, g0), (v1, g1) = sf.evaluate(y - e), sf.evaluate(y + e)
        lip = sf.hessian_bound() * 2e-9
        assert np.max(np.abs(g1 - g0)) <= lip + 1e-9
        assert np.max(np.abs(v1 - v0)) <= sf.gradient_bound() * 2e-9 + 1e-12


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_nonnegative_bounded_and_bounds_hold(seed):
    rng = np.random.default_rng(seed)
    h = np.where(rng.random(GRID.shape) < 0.6, rng.exponential(1.0, GRID.shape), 0.0)
    sf = SafetyFunction(GRID, h)
    y = rng.uniform(GRID.lower - 0.2, GRID.upper + 0.2, (300, 3))
    val, grad = sf.evaluate(y)
    assert np.all(np.isfinite(val)) and np.all(np.isfinite(grad))
    assert val.min() >= 0.0 and val.max() <= h.max() * (1 + 1e-12)
    assert np.linalg.norm(grad, axis=1).max() <= sf.gradient_bound() * (1 + 1e-12)
    # Hessian by differencing the analytic gradient; spectral norm against the bound.
    eps = 1e-6
    hess = np.stack([(sf.evaluate(y + eps * e)[1] - sf.evaluate(y - eps * e)[1]) / (2 * eps)
                     for e in np.eye(3)], axis=2)
    assert np.linalg.norm(hess, ord=2, axis=(1, 2)).max() <= sf.hessian_bound() * (1 + 1e-6)


def test_value_positive_needs_positive_sample_within_footprint():
    h = np.zeros(GRID.shape)
    h[5, 6, 4] = 1.0
    sf = SafetyFunction(GRID, h)
    rng = np.random.default_rng(5)
    y = GRID.index_to_world(np.array([5, 6, 4]) + rng.uniform(-2, 2, (4000, 3)))
    val, _ = sf.evaluate(y)
    u = np.abs(GRID.world_to_index(y) - [5, 6, 4])
    np.testing.assert_array_equal(val > 0, np.all(u < 1.5, axis=1))
    centre = GRID.index_to_world(np.array([[5.0, 6.0, 4.0]]))
    assert np.all(np.linalg.norm(y[val > 0] - centre, axis=1) < sf.footprint_radius)


def test_update_rate_and_query():
    rng = np.random.default_rng(6)
    h0, g = _smooth_random(rng), _smooth_random(rng)
    sf = SafetyFunction(GRID, h0, t=1.0)
    y = rng.uniform(GRID.lower, GRID.upper, (200, 3))
    q = sf.query(y)
    assert isinstance(q, FieldQuery) and np.all(q.dhdt == 0.0)
    sf.update(h0 + 0.25 * g, t=1.25)
    assert sf.t == 1.25
    q = sf.query(y)
    np.testing.assert_allclose(q.dhdt, SafetyFunction(GRID, g).evaluate(y)[0], atol=1e-12)
    val, grad = sf.evaluate(y)
    np.testing.assert_array_equal(q.value, val)
    np.testing.assert_array_equal(q.gradient, grad)
    assert sf.dhdt_bound() == pytest.approx(np.abs(g).max(), rel=1e-12)
    sf.reset(h0, t=0.0)
    assert np.all(sf.query(y).dhdt == 0.0) and sf.t == 0.0
    with pytest.raises(ValueError, match="read-only"):
        sf.h[0, 0, 0] = 1.0


def test_parallel_path_matches_serial():
    rng = np.random.default_rng(7)
    sf = SafetyFunction(GRID, _smooth_random(rng))
    y = rng.uniform(GRID.lower - 0.1, GRID.upper + 0.1, (sf.parallel_min_points + 10, 3))
    big = sf.query(y)
    small = sf.query(y[:100])
    np.testing.assert_array_equal(big.value[:100], small.value)
    np.testing.assert_array_equal(big.gradient[:100], small.gradient)


def test_bad_input():
    sf = SafetyFunction(GRID, np.zeros(GRID.shape))
    with pytest.raises(GridError, match="grid shape"):
        SafetyFunction(GRID, np.zeros((16, 12, 9)))
    with pytest.raises(GridError, match="VoxelGrid"):
        SafetyFunction("grid", np.zeros(GRID.shape))
    bad = np.zeros(GRID.shape)
    bad[1, 1, 1] = np.nan
    with pytest.raises(InvalidInputError, match="h contains 1 non-finite"):
        SafetyFunction(GRID, bad)
    with pytest.raises(InvalidInputError, match="h_new contains"):
        sf.update(bad, 1.0)
    with pytest.raises(InvalidParameterError, match="must increase"):
        sf.update(np.zeros(GRID.shape), 0.0)
    with pytest.raises(InvalidInputError, match=r"points must have shape \(N, 3\)"):
        sf.evaluate(np.zeros(3))
    with pytest.raises(InvalidInputError, match="points contains"):
        sf.query([[0.0, np.inf, 0.0]])
    fast = np.zeros((5000, 3))  # the in-kernel check on contiguous float64 input, both paths
    fast[3, 1] = np.nan
    for n in (10, 5000):
        with pytest.raises(InvalidInputError, match=r"non-finite values .* in 1 row"):
            sf.evaluate(fast[:n])
    val, grad = sf.evaluate(np.zeros((0, 3)))
    assert val.shape == (0,) and grad.shape == (0, 3)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_block_bounds_cover_the_exact_box_scan_and_stay_below_global(seed):
    from psf_gym.field_bounds import BLOCK, _scan

    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 14))
    grid = VoxelGrid((0, 0, 0), (0.04 * n,) * 3, (n, n, n))
    h = np.maximum(rng.normal(size=(n, n, n)).cumsum(0).cumsum(2) * 0.01, 0.0)
    psf = SafetyFunction(grid, h)
    centres = rng.uniform(-0.1, 0.04 * n + 0.1, (12, 3))
    radius = rng.uniform(0.0, 0.12, 12)
    gb, hb = psf.local_bounds(centres, radius)
    assert np.all(gb <= psf.gradient_bound() + 1e-12)
    assert np.all(hb <= psf.hessian_bound() * (1 + 1e-12) + 1e-12)
    inv = 1.0 / grid.spacing
    d = np.empty(9)
    for c, r, g, m in zip(centres, radius, gb, hb, strict=True):
        u = (c - grid.lower) * inv - 0.5
        lo = np.floor(np.clip(u - r * inv, -3.0, n + 2.0) + 0.5).astype(np.int64) - 1
        hi = np.floor(np.clip(u + r * inv, -3.0, n + 2.0) + 0.5).astype(np.int64) + 1
        _scan(np.ascontiguousarray(h, dtype=np.float64), lo, hi, d)
        exact_g = np.sqrt(d[:3] @ d[:3]) * inv
        exact_m = np.sqrt(d[3:6] @ d[3:6] + 2.0 * d[6:] @ d[6:]) * inv**2
        assert exact_g <= g * (1 + 1e-12) + 1e-15 and exact_m <= m * (1 + 1e-12) + 1e-15
        # the block cover is at most BLOCK - 1 cells wider per side than the box
        lo2, hi2 = lo - (BLOCK - 1), hi + (BLOCK - 1)
        _scan(np.ascontiguousarray(h, dtype=np.float64), lo2, hi2, d)
        assert g <= np.sqrt(d[:3] @ d[:3]) * inv * (1 + 1e-12) + 1e-15


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_every_block_fill_is_bitwise_the_checked_scan(seed):
    """The block fill's unchecked interior path and the checked edge path give exactly
    ``_scan``'s maxima, for every block of the cache (grid edges and the padding included)."""
    from psf_gym.field_bounds import _PAD, BLOCK, _fill_block, _scan

    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(9, 19, 3))  # (9+: some blocks are inner)
    h = rng.normal(size=shape) * rng.uniform(1e-3, 10.0)
    nb_ = tuple(-(-(n + 2 * _PAD) // BLOCK) for n in shape)
    blocks = np.full((*nb_, 9), -1.0)
    want = np.empty(9)
    inner = 0
    for b in np.ndindex(*nb_):
        _fill_block(h, blocks, *b)
        lo = np.array(b, dtype=np.int64) * BLOCK - _PAD
        hi = lo + BLOCK - 1
        _scan(h, lo, hi, want)
        np.testing.assert_array_equal(blocks[b], want)
        inner += bool(np.all(lo >= 1) and np.all(hi + 1 < np.array(shape)))
    assert inner > 0  # the unchecked path ran


def test_block_cache_is_dropped_on_update():
    grid = VoxelGrid((0, 0, 0), (0.4, 0.4, 0.4), (10, 10, 10))
    psf = SafetyFunction(grid, np.zeros((10, 10, 10)))
    g0, _ = psf.local_bounds(np.array([[0.2, 0.2, 0.2]]), np.array([0.05]))
    assert g0[0] == 0.0
    h = np.zeros((10, 10, 10))
    h[5, 5, 5] = 0.04
    psf.update(h, 1.0)
    g1, m1 = psf.local_bounds(np.array([[0.2, 0.2, 0.2]]), np.array([0.05]))
    # a lone peak: a first difference of 0.04 along every axis
    assert g1[0] == pytest.approx(np.sqrt(3.0) * 0.04 / grid.spacing) and m1[0] > 0.0


def _bits(a):
    return np.ascontiguousarray(a).view(np.int64)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans())
def test_fast_kernel_equals_the_reference_kernel_bit_for_bit(seed, with_rate):
    from psf_gym._field_kernels import _eval_range, _fast_range

    rng = np.random.default_rng(seed)
    h = _smooth_random(rng)
    h[rng.random(GRID.shape) < 0.3] = 0.0  # zeros and negative samples: signed-zero cases
    p = rng.normal(size=GRID.shape)
    dt_inv = float(rng.uniform(0.5, 200.0))
    n = 300
    # interior, near-face, outside and far-outside points, a few non-finite rows
    y = np.concatenate([_interior(rng, n // 3), _on_faces(rng, n // 3),
                        rng.uniform(GRID.lower - 0.3, GRID.upper + 0.3, (n - 2 * (n // 3), 3))])
    y[rng.integers(0, n, 3), rng.integers(0, 3, 3)] = np.nan
    out = [(np.empty(n), np.empty((n, 3)), np.empty(n)) for _ in range(2)]
    bad = [k(h, p, dt_inv, with_rate, GRID.lower, 1.0 / GRID.spacing, y, *o, 0, n)
           for k, o in zip((_eval_range, _fast_range), out, strict=True)]
    assert bad[0] == bad[1] == np.isnan(y).any(axis=1).sum()
    for a, b in zip(out[0][:2 + with_rate], out[1][:2 + with_rate], strict=True):
        np.testing.assert_array_equal(_bits(a), _bits(b))
    if with_rate:
        # The rate formed from h and p on the fly is bitwise the spline of the rate samples.
        r = (h - p) * dt_inv
        spline = (np.empty(n), np.empty((n, 3)), np.empty(n))
        _fast_range(r, r, 0.0, False, GRID.lower, 1.0 / GRID.spacing, y, *spline, 0, n)
        np.testing.assert_array_equal(_bits(out[1][2]), _bits(spline[0]))


def test_rate_queries_match_the_rate_field_and_need_no_rate_pass():
    rng = np.random.default_rng(12)
    h0, h1 = _smooth_random(rng), _smooth_random(rng)
    sf = SafetyFunction(GRID, h0, t=0.0)
    sf.update(h1, 0.25)
    h, prev, dt_inv, _, _ = sf.kernel_arrays()
    assert h is sf.h and prev is not h and dt_inv == 4.0 and sf._rate is None
    y = _interior(rng, 200)
    q = sf.query(y)
    np.testing.assert_allclose(sf.dhdt_field, (h1 - h0) * 4.0, rtol=0, atol=1e-12)
    twin = SafetyFunction(GRID, sf.dhdt_field)
    np.testing.assert_array_equal(q.dhdt, twin.evaluate(y)[0])
    assert not sf.dhdt_field.flags.writeable and sf.dhdt_field is sf.dhdt_field
    assert sf.dhdt_bound() == np.max(np.abs(sf.dhdt_field))


def test_update_with_the_same_samples_keeps_h_and_cache_and_zeroes_the_rate():
    rng = np.random.default_rng(8)
    sf = SafetyFunction(GRID, _smooth_random(rng))
    sf.update(_smooth_random(rng), 1.0)
    h = sf.h
    cache = sf.block_bounds()
    gb = sf.gradient_bound()
    sf.update(sf.h, 1.5)
    assert sf.h is h and sf.t == 1.5 and sf.block_bounds() is cache
    assert sf.gradient_bound() == gb and sf.dhdt_bound() == 0.0
    assert np.all(sf.query(_interior(rng, 50)).dhdt == 0.0)


def test_update_without_copy_adopts_the_array_and_never_overwrites_a_held_rate():
    rng = np.random.default_rng(9)
    h0 = _smooth_random(rng)
    sf = SafetyFunction(GRID, h0)
    h1 = h0 + 1.0
    sf.update(h1, 0.5, copy=False)
    assert sf.h is h1 and not h1.flags.writeable
    held = sf.dhdt_field  # a caller's reference: the next update must not reuse it
    np.testing.assert_allclose(held, 2.0)
    sf.update(h1 + 3.0, 1.0)
    np.testing.assert_allclose(held, 2.0)
    np.testing.assert_allclose(sf.dhdt_field, 6.0)
    with pytest.raises(InvalidParameterError, match="copy=False"):
        sf.update(np.asfortranarray(h0), 2.0, copy=False)
    with pytest.raises(InvalidParameterError, match="copy=False"):
        sf.update(h0.astype(np.float32), 2.0, copy=False)
    bad = h0.copy()
    bad[2, 2, 2] = np.inf
    with pytest.raises(InvalidInputError, match="h_new contains 1 non-finite"):
        sf.update(bad, 2.0, copy=False)
