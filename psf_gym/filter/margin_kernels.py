"""Compiled kernels of the sampled-data margin (:mod:`psf_gym.filter.margin` derives it).

Each kernel handles every sample of one call: grown axis distances d̄, acceleration
coefficients c, the margin coefficients k of the QP rows and the exact curvature K_i(v) at
one velocity, all (M, ...) arrays in, (M, ...) arrays out. The QP rows, their certification
and the reach of the local field bounds are assembled from them.
"""

from __future__ import annotations

import numba as nb
import numpy as np


# Every kernel below loops over the samples itself, with the per-sample arithmetic written
# out in the loop body: numba passes each array argument of a call (inlined or not) with a
# reference-count round trip, whose atomic operations also keep LLVM from hoisting loads,
# and per-sample helper calls made the row assembly ~2.5x slower. Scalar helpers are free.
@nb.njit(cache=True, fastmath=False)
def axis_distances(jac, out):
    """d_ij = |J_i[:, j]| (M, n) [m] of ``jac`` (M, 3, n): sample i's distance from axis j."""
    for i in range(jac.shape[0]):
        for j in range(jac.shape[2]):
            out[i, j] = np.sqrt(jac[i, 0, j] ** 2 + jac[i, 1, j] ** 2 + jac[i, 2, j] ** 2)


@nb.njit(cache=True, fastmath=False)
def grown_all(dist, support, v_bound, dt, out):
    """Grown axis distances d̄ (M, n) [m] over one period from d(0) = ``dist`` (M, n).

    d(s) ≤ exp(B s) d(0), (B x)_j = Σ_{k>j} v̄_k x_k on the joints supporting the sample.
    B is strictly upper triangular, so the series ends after top + 1 terms (top: the last
    supporting joint), and the m-th term vanishes exactly beyond joint top − m: the sweep
    starts at top − m + 1 (the same sums in the same order as a sweep over all n joints,
    without its exact zeros; every quantity is ≥ 0, so no signed zero differs).
    """
    n = v_bound.shape[0]
    term = np.empty(n)
    for i in range(dist.shape[0]):
        top = -1
        for j in range(n):
            term[j] = dist[i, j] if support[i, j] else 0.0
            out[i, j] = term[j]
            if support[i, j]:
                top = j
        for m in range(1, top + 1):
            suffix = 0.0
            nonzero = False
            for j in range(top - m + 1, -1, -1):
                old = term[j]
                term[j] = (dt / m) * suffix if support[i, j] else 0.0
                suffix += v_bound[j] * old
                out[i, j] += term[j]
                nonzero = nonzero or term[j] != 0.0
            if not nonzero:
                break


@nb.njit(cache=True, fastmath=False)
def acceleration_all(dbar, support, v_bound, c):
    """|ÿ_i| ≤ Σ_j c_ij |v_j|: c (M, n) from the grown distances ``dbar`` (M, n)."""
    n = v_bound.shape[0]
    total = 0.0
    for j in range(n):
        total += v_bound[j]
    for i in range(dbar.shape[0]):
        suffix = 0.0
        prefix = total
        for j in range(n - 1, -1, -1):
            suffix += v_bound[j] * dbar[i, j]
            prefix -= v_bound[j]  # now sum_{k<j} vb_k
            c[i, j] = 2.0 * dbar[i, j] * prefix + suffix if support[i, j] else 0.0


@nb.njit(cache=True, fastmath=False)
def coefficients_all(dbar, c, grad_norm, v_bound, dt, hess, grad_bound, dhdt_lip, out):
    """Margin coefficients k (M, n) from d̄, c (M, n), |∇h| (M,) and per-row M_h, L_h (M,)."""
    n = v_bound.shape[0]
    for i in range(dbar.shape[0]):
        speed = 0.0
        for j in range(n):
            speed += v_bound[j] * dbar[i, j]
        lip = min(grad_bound[i], grad_norm[i] + hess[i] * dt * speed)
        for j in range(n):
            out[i, j] = hess[i] * speed * dbar[i, j] + lip * c[i, j] + 2.0 * dhdt_lip * dbar[i, j]


@nb.njit(cache=True, fastmath=False)
def gradient_norms(gradient, out):
    """|∇h| (M,) of ``gradient`` (M, 3)."""
    for i in range(gradient.shape[0]):
        out[i] = np.sqrt(gradient[i, 0] ** 2 + gradient[i, 1] ** 2 + gradient[i, 2] ** 2)


@nb.njit(cache=True, fastmath=False)
def _curvature(e0, e1, e2, acc, lin, grad_norm, dt, hess, grad_bound, dhdt_lip):
    """K from |J v| = |(e0, e1, e2)|, the acceleration bound ``acc`` and the ℓ1 speed
    bound ``lin`` (the common tail of :func:`curvature_at` and :func:`candidate_all`)."""
    speed = min(np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) + dt * acc, lin)
    lip = min(grad_bound, grad_norm + hess * dt * speed)
    return hess * speed * speed + lip * acc + 2.0 * dhdt_lip * speed


@nb.njit(cache=True, fastmath=False)
def curvature_at(jac_i, dbar, c, grad_norm, v, dt, hess, grad_bound, dhdt_lip):
    """K_i(v) for one given v in the box: the bound used to verify a candidate velocity.

    The speed bound is the smaller of two valid ones, |J_i v| + dt·A(v) (exact at τ = 0,
    grown by the acceleration bound A(v) = Σ_j c_j|v_j|) and Σ_j dbar_j|v_j|, so K_i(v) never
    exceeds the linear-in-s row of the QP.
    """
    n = v.shape[0]
    acc = 0.0
    lin = 0.0
    e0 = e1 = e2 = 0.0
    for j in range(n):
        a = abs(v[j])
        acc += c[j] * a
        lin += dbar[j] * a
        e0 += jac_i[0, j] * v[j]
        e1 += jac_i[1, j] * v[j]
        e2 += jac_i[2, j] * v[j]
    return _curvature(e0, e1, e2, acc, lin, grad_norm, dt, hess, grad_bound, dhdt_lip)


@nb.njit(cache=True, fastmath=False)
def candidate_all(jac, support, dbar, grad_norm, v, dt, hess, grad_bound, dhdt_lip, out):
    """K_i(v) (M,) of every sample at one v (:func:`candidate_curvature`); ``jac`` (M, 3, n),
    ``support``, ``dbar`` (M, n), ``grad_norm``, ``hess``, ``grad_bound`` (M,)."""
    n = v.shape[0]
    for i in range(jac.shape[0]):
        suffix = 0.0
        acc = 0.0
        for j in range(n - 1, -1, -1):
            suffix += abs(v[j]) * dbar[i, j]  # Σ_{k≥j}|v_k|·d̄_k, summed without cancellation
            if support[i, j]:
                acc += abs(v[j]) * suffix
        prefix = 0.0
        lin = 0.0
        e0 = e1 = e2 = 0.0
        for j in range(n):
            a = abs(v[j])
            if support[i, j]:
                acc += a * 2.0 * dbar[i, j] * prefix
            prefix += a
            lin += dbar[i, j] * a
            e0 += jac[i, 0, j] * v[j]
            e1 += jac[i, 1, j] * v[j]
            e2 += jac[i, 2, j] * v[j]
        out[i] = _curvature(e0, e1, e2, acc, lin, grad_norm[i], dt, hess[i], grad_bound[i],
                            dhdt_lip)


@nb.njit(cache=True, fastmath=False)
def candidate_curvature(jac_i, support_row, dbar, grad_norm, v, dt, hess, grad_bound,
                        dhdt_lip):
    """K_i(v) for one given v in the box, with the acceleration bound taken at v itself.

    The bound on |ÿ| of :mod:`psf_gym.filter.margin` holds with |v_k| in place of the box v̄_k (the
    box only bounded |v_k|, which is constant over the period), so at a given v it is the
    quadratic form A(v) = Σ_j |v_j|·(2·d̄_j·Σ_{k<j}|v_k| + Σ_{k≥j}|v_k|·d̄_k) instead of
    Σ_j c_j|v_j|: a factor |v|/v̄ tighter for a slow velocity in a wide box. d̄ (``dbar``)
    is the box's grown axis distance, valid for any v in the box.
    """
    out = np.empty(1)
    candidate_all(np.expand_dims(jac_i, 0), np.expand_dims(support_row, 0),
                  np.expand_dims(dbar, 0), np.full(1, grad_norm), v, dt, np.full(1, hess),
                  np.full(1, grad_bound), dhdt_lip, out)
    return out[0]


@nb.njit(cache=True, fastmath=False)
def _kinematic_all(jac, support, v_bound, dt, dbar, c):
    dist = np.empty(dbar.shape)
    axis_distances(jac, dist)
    grown_all(dist, support, v_bound, dt, dbar)
    acceleration_all(dbar, support, v_bound, c)


@nb.njit(cache=True, fastmath=False)
def _margin_all(jac, support, gradient, v_bound, dt, hess, grad_bound, dhdt_lip, out):
    m = jac.shape[0]
    dbar, c, gn = np.empty(out.shape), np.empty(out.shape), np.empty(m)
    _kinematic_all(jac, support, v_bound, dt, dbar, c)
    gradient_norms(gradient, gn)
    coefficients_all(dbar, c, gn, v_bound, dt, np.full(m, hess), np.full(m, grad_bound),
                     dhdt_lip, out)


@nb.njit(cache=True, fastmath=False)
def reach_all(jac, support, v_bound, dt, out):
    """Reach ρ_i = dt·Σ_j d̄_ij v̄_j (N,) [m]: no sample moves farther in one hold period."""
    dist = np.empty((jac.shape[0], jac.shape[2]))
    dbar = np.empty(dist.shape)
    axis_distances(jac, dist)
    grown_all(dist, support, v_bound, dt, dbar)
    for i in range(jac.shape[0]):
        s = 0.0
        for j in range(v_bound.shape[0]):
            s += dbar[i, j] * v_bound[j]
        out[i] = dt * s
