"""Exact certification of a candidate velocity against the filter's QP rows.

The QP's CBF rows carry the sampled-data margin through the speed scale s with a coefficient
that is exact only at one reference velocity (:class:`~psf_gym.filter.constraints.SampleCBF`).
Whatever the solver returns is therefore re-checked here with the margin (dt/2)·K_i(v) of
:func:`~psf_gym.filter.margin.candidate_curvature` at that very velocity: only a velocity these
kernels certify is ever returned as safe.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym.filter.margin_kernels import candidate_all, gradient_norms
from psf_gym.filter.qp import _lift


@nb.njit(cache=True, fastmath=False)
def exact_violation(A, lower, upper, lo, hi, x, r0, r1, scol, jac, gradient, support, dbar,
                    dt, hess, grad_bound, dhdt_lip, margin):
    """Largest violation at x of every bound and row, the CBF rows r0:r1 with the exact
    margin (dt/2)·K_i(v) of :func:`~psf_gym.filter.margin.candidate_curvature` in place of
    their s column (written to ``margin``); ≤ 0 means x is certified. ``hess`` and
    ``grad_bound`` are per row (M,)."""
    n = jac.shape[2]
    if scol >= 0:
        gn = np.empty(r1 - r0)
        gradient_norms(gradient, gn)
        candidate_all(jac, support, dbar, gn, x[:n], dt, hess, grad_bound, dhdt_lip, margin)
        for i in range(r1 - r0):
            margin[i] = 0.5 * dt * margin[i]
    else:
        margin[:] = 0.0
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
            s -= margin[r - r0]
        worst = max(worst, lower[r] - s, s - upper[r])
    return worst


@nb.njit(cache=True, fastmath=False)
def violation_lower_bound(A, lower, upper, lo, hi, x, r0, r1, scol):
    """A lower bound of :func:`exact_violation` at x without any margin: every bound and
    row exactly, the CBF rows r0:r1 by their lower side without the margin (and without
    their s column). The margin is ≥ 0 and only lowers those rows' left-hand side, and
    each sum is taken in the same order, so a result > 0 proves (in floating point too)
    that x is not certified, for the price of the row products alone."""
    worst = -np.inf
    for j in range(x.shape[0]):
        worst = max(worst, lo[j] - x[j], x[j] - hi[j])
    for r in range(A.shape[0]):
        s = 0.0
        cbf = r0 <= r < r1
        for j in range(x.shape[0]):
            if not (cbf and j == scol):
                s += A[r, j] * x[j]
        worst = max(worst, lower[r] - s) if cbf else max(worst, lower[r] - s, s - upper[r])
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


@nb.njit(cache=True, fastmath=False)
def scan_line(base, d, steps, A, lower, upper, lo, hi, x, scol_lift, dcol, sigcol, r0, r1, scol,
              jac, gradient, support, dbar, dt, hess, grad_bound, dhdt_lip, margin, tol, v_out):
    """First k with v = base + steps[k]·d inside the box [lo, hi] (first n entries) and
    :func:`exact_violation` ≤ ``tol`` at its lifted variables, or -1; stops at the first v
    outside the box. The same v, lift and test, in the same order, as a Python loop over
    ``steps`` (``v_out`` = that v clipped to the box)."""
    n = base.shape[0]
    v = np.empty(n)
    for k in range(steps.shape[0]):
        lam = steps[k]
        for j in range(n):
            v[j] = base[j] + lam * d[j]
        for j in range(n):
            if v[j] < lo[j] - 1e-12 or v[j] > hi[j] + 1e-12:
                return -1
        _lift(v, lo, hi, x, scol_lift, dcol, sigcol, 0.0)
        if exact_violation(A, lower, upper, lo, hi, x, r0, r1, scol, jac, gradient, support,
                           dbar, dt, hess, grad_bound, dhdt_lip, margin) <= tol:
            for j in range(n):
                v_out[j] = min(max(v[j], lo[j]), hi[j])
            return k
    return -1
