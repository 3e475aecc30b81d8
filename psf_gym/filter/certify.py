"""Exact certification of a candidate velocity against the filter's QP rows.

The QP's CBF rows carry the sampled-data margin through the speed scale s with a coefficient
that is exact only at one reference velocity (:class:`~psf_gym.filter.constraints.SampleCBF`).
Whatever the solver returns is therefore re-checked here with the margin (dt/2)·K_i(v) of
:func:`~psf_gym.filter.margin.candidate_at` at that very velocity: only a velocity these
kernels certify is ever returned as safe.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym.filter.margin import candidate_at


@nb.njit(cache=True, fastmath=False)
def exact_violation(A, lower, upper, lo, hi, x, r0, r1, scol, jac, gradient, support, dbar,
                    dt, hess, grad_bound, dhdt_lip, margin):
    """Largest violation at x of every bound and row, the CBF rows r0:r1 with the exact
    margin (dt/2)·K_i(v) of :func:`~psf_gym.filter.margin.candidate_curvature` in place of
    their s column (written to ``margin``); ≤ 0 means x is certified. ``hess`` and
    ``grad_bound`` are per row (M,)."""
    n = jac.shape[2]
    v = x[:n]
    worst = -np.inf
    for j in range(x.shape[0]):
        worst = max(worst, lo[j] - x[j], x[j] - hi[j])
    for r in range(A.shape[0]):
        s = 0.0
        cbf = r0 <= r < r1
        for j in range(x.shape[0]):
            if not (cbf and j == scol):
                s += A[r, j] * x[j]
        if cbf and scol >= 0:
            i = r - r0
            gn = np.sqrt(gradient[i, 0] ** 2 + gradient[i, 1] ** 2 + gradient[i, 2] ** 2)
            mg = 0.5 * dt * candidate_at(jac, i, support, dbar, gn, v, dt, hess[i],
                                         grad_bound[i], dhdt_lip)
            margin[i] = mg
            s -= mg
        elif cbf:
            margin[r - r0] = 0.0
        worst = max(worst, lower[r] - s, s - upper[r])
    return worst


@nb.njit(cache=True, fastmath=False)
def _certify(A, lower, upper, lo, hi, x, r0, r1, scol, jac, gradient, support, dbar, dt, hess,
             grad_bound, dhdt_lip, margin, v_out):
    """:func:`exact_violation` at x, inf if x is not finite (``margin`` then untouched);
    ``v_out`` (n,) = x[:n] clipped to [lo, hi] (the solver's round-off at the bounds)."""
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return np.inf
    worst = exact_violation(A, lower, upper, lo, hi, x, r0, r1, scol, jac, gradient, support,
                            dbar, dt, hess, grad_bound, dhdt_lip, margin)
    for j in range(v_out.shape[0]):
        v_out[j] = min(max(x[j], lo[j]), hi[j])
    return worst
