"""Red-black successive over-relaxation (the paper's solver) on the masked 7-point problem."""

from __future__ import annotations

import math

import numpy as np

from psf_gym.errors import InvalidParameterError, SolverError
from psf_gym.poisson import _stencil as st
from psf_gym.poisson._problem import Problem, bad_initial_error, worse_than_none
from psf_gym.poisson.hierarchy import Level

CHECK_EVERY = 10
"""Sweeps between residual checks (a check costs about half a sweep)."""


def box_optimal_omega(shape: tuple[int, ...]) -> float:
    """Optimal SOR factor for the Dirichlet box of ``shape`` cells (Young's formula).

    ``ρ_J = mean_d cos(π / (n_d + 1))`` is the Jacobi spectral radius of the 7-point Laplacian
    on the box, and ``ω = 2 / (1 + sqrt(1 - ρ_J²))``. Obstacles only shrink the domain (smaller
    ρ_J), so this slightly over-relaxes there, which SOR tolerates well.
    """
    rho = sum(math.cos(math.pi / (n + 1)) for n in shape) / len(shape)
    return 2.0 / (1.0 + math.sqrt(max(1.0 - rho * rho, 0.0)))


def check_omega(omega: float | None, default: float) -> float:
    """Return ``default`` for None, else ``omega`` if it lies in (0, 2) (SOR converges there)."""
    if omega is None:
        return default
    try:
        w = float(omega)
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(f"omega must be a number in (0, 2), got {omega!r}") from exc
    if not (0.0 < w < 2.0):
        raise InvalidParameterError(f"omega must lie in (0, 2) for convergence, got {omega!r}")
    return w


def default_max_sweeps(shape: tuple[int, ...]) -> int:
    """Generous sweep cap: ~40 x the box's SOR error-decay time (1 / (ω - 1))."""
    n = max(shape)
    return max(200, 40 * 2 * (n + 1))


def solve_sor(prob: Problem, omega: float | None = None) -> tuple[np.ndarray, float, int, bool]:
    """Red-black SOR from ``prob.initial`` (or 0) until the relative residual reaches tol.

    Args:
        prob: Validated problem.
        omega: Over-relaxation factor in (0, 2); None = :func:`box_optimal_omega`.

    Returns:
        (h (nx, ny, nz), relative residual, sweeps, converged).
    """
    omega = check_omega(omega, box_optimal_omega(prob.shape))
    max_iter = default_max_sweeps(prob.shape) if prob.max_iter is None else prob.max_iter
    lev = Level(prob.shape, prob.spacing)
    lev.parallel = True  # the fine grid is the only level: always worth the threads
    lev.nfree = int(st.load_mask(lev.m, prob.free))
    const = prob.forcing is None
    if const:
        b, bc = st.dummy_rhs(), prob.fconst
    else:
        b, bc = lev.b, 0.0
        st.load_padded(lev.b, prob.forcing, lev.m)
    if prob.initial is not None:
        bad = st.load_padded(lev.x, prob.initial, lev.m)
        if bad:
            raise bad_initial_error(bad)
    h = np.empty(prob.shape)
    if prob.fnorm == 0.0:
        h.fill(0.0)
        return h, 0.0, 0, True
    inv_s2 = 1.0 / lev.s2
    sweeps = 0
    warm = prob.initial is not None
    while True:
        r2 = st.residual_norm2(lev.x, lev.m, b, bc, const, lev.d, True, inv_s2)
        rel = math.sqrt(r2) / prob.fnorm
        if warm and worse_than_none(rel):
            lev.x.fill(0.0)
            warm = False
            continue
        warm = False
        if rel <= prob.tol or sweeps >= max_iter or not math.isfinite(rel):
            break
        for _ in range(min(CHECK_EVERY, max_iter - sweeps)):
            lev.sweep(b, bc, const, omega)
            sweeps += 1
    if not math.isfinite(rel):
        raise SolverError(f"red-black SOR diverged (omega={omega}); use omega in (0, 2)")
    st.store_interior(h, lev.x)
    return h, rel, sweeps, rel <= prob.tol
