"""Tests of the full-multigrid start and the fused final pass of the cold multigrid solve."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_poisson import direct_solve, residual_rel, scene

from psf_gym.poisson import mixed, multigrid, solve


def _lambda_min_box(shape, spacing):
    """Smallest eigenvalue of the negative 7-point Laplacian on the whole Dirichlet box [1/m^2].

    Any free subset has a larger one (Dirichlet monotonicity), so ``||e||_2 <= ||r||_2 / λ``
    bounds the error of a solve whose residual is r.
    """
    return sum(4.0 / spacing**2 * np.sin(np.pi / (2 * (n + 1))) ** 2 for n in shape)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(st.integers(2, 11), st.integers(2, 11), st.integers(2, 11)),
    density=st.floats(0.3, 1.0),
    seed=st.integers(0, 2**31 - 1),
    bc=st.sampled_from([-1.0, -2.5, 0.7]),
)
def test_constant_restriction_is_the_residual_of_zero(shape, density, seed, bc):
    from psf_gym.poisson.hierarchy import Level
    from psf_gym.poisson.split_level import SplitFine

    rng = np.random.default_rng(seed)
    free = rng.random(shape) < density
    fine = SplitFine(shape, np.float32)
    fine.spacing = 0.1
    fine.load_mask(free)
    cshape = tuple((n + 1) // 2 for n in shape)
    a = Level(cshape, 0.2, coarse=True)
    b = Level(cshape, 0.2, coarse=True)
    a.m[...] = b.m[...] = (rng.random(a.m.shape) < 0.7).astype(np.uint8)
    a.b[1:-1, 1:-1, 1:-1] = np.nan  # every interior entry must be written (ghosts stay 0)
    fine.x[...] = rng.normal(size=fine.x.shape).astype(np.float32)  # ignored by the new path
    fine.restrict_constant(bc, a)
    fine.x[...] = 0.0
    fine.restrict_residual(fine.dummy, bc, True, b)
    np.testing.assert_allclose(a.b, b.b, rtol=1e-6, atol=0.0)
    # Children count: the interior mean is bc * (free children) / 8.
    pad = np.zeros(tuple(2 * n for n in cshape))
    pad[: shape[0], : shape[1], : shape[2]] = free
    count = pad.reshape(cshape[0], 2, cshape[1], 2, cshape[2], 2).sum(axis=(1, 3, 5))
    if np.all(a.m == 0):  # nothing folded: the raw mean survives
        np.testing.assert_allclose(a.b[1:-1, 1:-1, 1:-1], bc * count / 8.0, rtol=1e-6)


@pytest.mark.parametrize("n", [13, 24])
def test_cold_solve_error_within_residual_bound(n):
    free, s = scene(n)
    ref = direct_solve(free, s)
    out = solve(free, s, tol=1e-6)
    assert out.converged and out.iterations <= 7  # FMG + <= 6 cycles (was 8 at n=13)
    rel = residual_rel(out.h, free, s, -1.0)
    assert out.residual == pytest.approx(rel, rel=1e-9)
    assert np.all(out.h[~free] == 0.0) and np.all(out.h[free] > 0.0)
    fnorm = np.sqrt(free.sum())
    bound = out.residual * fnorm / _lambda_min_box(free.shape, s)
    assert np.linalg.norm(out.h - ref) <= bound * (1 + 1e-9)
    assert np.linalg.norm(out.h - ref) > 0.0 or out.residual < 1e-14


def test_fmg_alone_is_honest_and_mixed_matches_float64(monkeypatch):
    free, s = scene(24)
    start = solve(free, s, tol=1e-12, max_iter=1)  # the FMG pass only
    assert not start.converged and start.iterations == 1
    assert start.residual == pytest.approx(residual_rel(start.h, free, s, -1.0), rel=1e-6)
    assert start.residual < 0.5  # one FMG pass lands well below the zero start's 1
    mixed_out = solve(free, s, tol=1e-9)
    monkeypatch.setattr(mixed, "ENABLED", False)
    f64 = solve(free, s, tol=1e-9)
    assert mixed_out.converged and f64.converged
    assert mixed_out.iterations <= f64.iterations + 1
    bound = 2e-9 * np.sqrt(free.sum()) / _lambda_min_box(free.shape, s)
    assert np.linalg.norm(mixed_out.h - f64.h) <= bound


def test_more_fine_sweeps_converge_faster(monkeypatch):
    free, s = scene(24)
    counts = {}
    for nu in (1, multigrid.NU_FINE):
        monkeypatch.setattr(multigrid, "NU_FINE", nu)
        counts[nu] = solve(free, s, tol=1e-8).iterations
    assert counts[multigrid.NU_FINE] < counts[1]
