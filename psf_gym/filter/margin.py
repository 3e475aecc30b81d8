"""Sampled-data margin: a CBF condition at t that keeps h ≥ 0 over the whole hold period.

An environment holds the joint velocity v for one control period dt, so a sample moves along
y(τ) = φ(q + τv), τ ∈ [0, dt]. Write H(τ) = h(y(τ), t + τ). H' is Lipschitz (h is C¹ with a
Lipschitz gradient), so Taylor's theorem gives, for τ ∈ [0, dt],

    H(τ) ≥ H(0) + τ·H'(0) − τ²/2 · K,      K ≥ sup_{s∈[0,dt]} |H''(s)|,

and the QP row ``H'(0) ≥ −α·h + (dt/2)·K`` implies H(τ) ≥ (1 − ατ)·h + τ(dt − τ)·K/2 ≥ 0 on
the whole interval whenever h ≥ 0 and α·dt ≤ 1 — not only at the sampling instants.

Bounding K. For a serial chain of revolute joints ordered base → tip, joint j with unit axis
ω_j, let d_j = |J[:, j]| be the distance of the point from axis j (the Jacobian column of a
revolute joint is ω_j × (y − o_j)). With v constant, |v_j| ≤ v̄_j (the QP's box):

* ``|ẏ| ≤ S(v) = Σ_j d̄_j |v_j|``, d̄_j bounding d_j over the period. Only joints k > j move
  the point relative to axis j, so ḋ_j ≤ Σ_{k>j} v̄_k d_k: a cooperative linear system with a
  nilpotent matrix B, hence d(s) ≤ exp(B·dt)·d(0) exactly as a finite sum (:func:`grown_distances`).
* ``|ÿ| ≤ Σ_j c_j |v_j|``, c_j = 2·d̄_j·Σ_{k<j} v̄_k + Σ_{k≥j} v̄_k d̄_k: differentiate
  ẏ = Σ_j v_j ω_j × (y − p_j) with p_j the foot of the perpendicular on axis j, and use
  |ω̇_j| ≤ Σ_{k<j}|v_k| (centripetal and Coriolis terms of the chain).
* ``|∇h(y(s))| ≤ L̃ = min(L_h, |∇h(y(0))| + M_h·dt·S̄)``, S̄ = S(v̄), with M_h the Lipschitz
  constant of ∇h (the field's Hessian bound) and L_h a global gradient bound (may be inf).
* ``|H''| ≤ M_h|ẏ|² + L̃|ÿ| + 2 L_t|ẏ|`` (L_t: Lipschitz constant of ∂h/∂t in space, for a
  field that moves affinely in time over one period; 0 for a static one), and |ẏ|² ≤ S̄·S(v).

So K ≤ Σ_j k_j |v_j| with k_j = M_h·S̄·d̄_j + L̃·c_j + 2·L_t·d̄_j, linear in |v|: the QP
carries |v| through auxiliary variables w ≥ |v| and the margin vanishes at v = 0, so braking
stays feasible for a static field. Joints that never move a sample (structurally zero
Jacobian columns, found once by :func:`joint_support`) contribute nothing.

For one given v the speed bound can be sharpened to min(|J v| + dt·Σ_j c_j|v_j|, S(v)),
exact at τ = 0 instead of the ℓ1 sum over joints: :func:`curvature_at` gives that K(v),
never above the linear form. :func:`candidate_curvature` (what the filter certifies with)
also takes the acceleration bound at v itself (|v_k| for v̄_k), a factor |v|/v̄ tighter.
"""

from __future__ import annotations

import numba as nb
import numpy as np


# The kernels below read sample i of (M, ...) arrays by index instead of taking row views:
# a view costs a reference-count round trip in numba, several per row and call.
@nb.njit(cache=True, fastmath=False, inline="always")
def _grow(d, support, i, v_bound, dt, out, term):
    # d(s) <= exp(B s) d(0), (B x)_j = sum_{k>j} vb_k x_k on the joints supporting sample i;
    # B is strictly upper triangular, so the series ends after top + 1 terms (top: the last
    # supporting joint), and the m-th term vanishes exactly beyond joint top - m: the sweep
    # starts at top - m + 1 (the same sums in the same order as a sweep over all n joints,
    # without its exact zeros; every quantity is >= 0, so no signed zero differs).
    n = d.shape[0]
    top = -1
    for j in range(n):
        term[j] = d[j] if support[i, j] else 0.0
        out[j] = term[j]
        if support[i, j]:
            top = j
    for m in range(1, top + 1):
        suffix = 0.0
        nonzero = False
        for j in range(top - m + 1, -1, -1):
            old = term[j]
            term[j] = (dt / m) * suffix if support[i, j] else 0.0
            suffix += v_bound[j] * old
            out[j] += term[j]
            nonzero = nonzero or term[j] != 0.0
        if not nonzero:
            break


@nb.njit(cache=True, fastmath=False, inline="always")
def _kinematic_at(jac, i, support, v_bound, dt, d, term, dbar, c):
    # dbar (n,): axis distances of sample i grown over the period; c (n,): |ÿ| ≤ Σ_j c_j|v_j|
    # coefficients; d, term (n,): scratch.
    n = v_bound.shape[0]
    for j in range(n):
        d[j] = np.sqrt(jac[i, 0, j] ** 2 + jac[i, 1, j] ** 2 + jac[i, 2, j] ** 2)
    _grow(d, support, i, v_bound, dt, dbar, term)
    suffix = 0.0
    prefix = 0.0
    for j in range(n):
        prefix += v_bound[j]
    for j in range(n - 1, -1, -1):
        suffix += v_bound[j] * dbar[j]
        prefix -= v_bound[j]  # now sum_{k<j} vb_k
        c[j] = 2.0 * dbar[j] * prefix + suffix if support[i, j] else 0.0


@nb.njit(cache=True, fastmath=False, inline="always")
def margin_at(jac, i, support, grad_norm, v_bound, dt, hess, grad_bound, dhdt_lip, out, d,
              term, dbar, c):
    """Margin coefficients k (n,) of sample i of ``jac`` (M, 3, n); also writes its grown
    axis distances ``dbar`` and acceleration coefficients ``c`` (n,); ``d``, ``term``:
    (n,) scratch. See the module docstring."""
    n = v_bound.shape[0]
    _kinematic_at(jac, i, support, v_bound, dt, d, term, dbar, c)
    speed = 0.0
    for j in range(n):
        speed += v_bound[j] * dbar[j]
    lip = min(grad_bound, grad_norm + hess * dt * speed)
    for j in range(n):
        out[j] = hess * speed * dbar[j] + lip * c[j] + 2.0 * dhdt_lip * dbar[j]


@nb.njit(cache=True, fastmath=False)
def margin_row(jac_i, support_row, grad_norm, v_bound, dt, hess, grad_bound, dhdt_lip, out,
               work):
    """Margin coefficients k (n,) of one sample (``work``: (4, n) scratch, rows 2 and 3 then
    hold d̄ and c); see the module docstring and :func:`margin_at`."""
    margin_at(np.expand_dims(jac_i, 0), 0, np.expand_dims(support_row, 0), grad_norm, v_bound,
              dt, hess, grad_bound, dhdt_lip, out, work[0], work[1], work[2], work[3])


@nb.njit(cache=True, fastmath=False)
def _curvature(e0, e1, e2, acc, lin, grad_norm, dt, hess, grad_bound, dhdt_lip):
    """K from |J v| = |(e0, e1, e2)|, the acceleration bound ``acc`` and the ℓ1 speed
    bound ``lin`` (the common tail of :func:`curvature_at` and :func:`candidate_curvature`)."""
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


@nb.njit(cache=True, fastmath=False, inline="always")
def candidate_at(jac, i, support, dbar, grad_norm, v, dt, hess, grad_bound, dhdt_lip):
    """:func:`candidate_curvature` of sample i of ``jac`` (M, 3, n), ``support`` and
    ``dbar`` (M, n)."""
    n = v.shape[0]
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
    return _curvature(e0, e1, e2, acc, lin, grad_norm, dt, hess, grad_bound, dhdt_lip)


@nb.njit(cache=True, fastmath=False)
def candidate_curvature(jac_i, support_row, dbar, grad_norm, v, dt, hess, grad_bound,
                        dhdt_lip):
    """K_i(v) for one given v in the box, with the acceleration bound taken at v itself.

    The bound on |ÿ| of the module docstring holds with |v_k| in place of the box v̄_k (the
    box only bounded |v_k|, which is constant over the period), so at a given v it is the
    quadratic form A(v) = Σ_j |v_j|·(2·d̄_j·Σ_{k<j}|v_k| + Σ_{k≥j}|v_k|·d̄_k) instead of
    Σ_j c_j|v_j|: a factor |v|/v̄ tighter for a slow velocity in a wide box. d̄ (``dbar``)
    is the box's grown axis distance, valid for any v in the box.
    """
    return candidate_at(np.expand_dims(jac_i, 0), 0, np.expand_dims(support_row, 0),
                        np.expand_dims(dbar, 0), grad_norm, v, dt, hess, grad_bound, dhdt_lip)


@nb.njit(cache=True, fastmath=False)
def _kinematic_all(jac, support, v_bound, dt, dbar, c):
    n = v_bound.shape[0]
    d, term, db, cc = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(jac.shape[0]):
        _kinematic_at(jac, i, support, v_bound, dt, d, term, db, cc)
        for j in range(n):
            dbar[i, j], c[i, j] = db[j], cc[j]


@nb.njit(cache=True, fastmath=False)
def _margin_all(jac, support, gradient, v_bound, dt, hess, grad_bound, dhdt_lip, out):
    n = v_bound.shape[0]
    k, d, term, db, cc = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(jac.shape[0]):
        g = np.sqrt(gradient[i, 0] ** 2 + gradient[i, 1] ** 2 + gradient[i, 2] ** 2)
        margin_at(jac, i, support, g, v_bound, dt, hess, grad_bound, dhdt_lip, k, d, term, db,
                  cc)
        for j in range(n):
            out[i, j] = k[j]


@nb.njit(cache=True, fastmath=False)
def reach_all(jac, support, v_bound, dt, out):
    """Reach ρ_i = dt·Σ_j d̄_ij v̄_j (N,) [m]: no sample moves farther in one hold period."""
    n = v_bound.shape[0]
    d = np.empty(n)
    dbar = np.empty(n)
    term = np.empty(n)
    for i in range(jac.shape[0]):
        for j in range(n):
            d[j] = np.sqrt(jac[i, 0, j] ** 2 + jac[i, 1, j] ** 2 + jac[i, 2, j] ** 2)
        _grow(d, support, i, v_bound, dt, dbar, term)
        s = 0.0
        for j in range(n):
            s += dbar[j] * v_bound[j]
        out[i] = dt * s


def _prepare(jacobians, v_bound, support):
    jac = np.ascontiguousarray(jacobians, dtype=np.float64)
    vb = np.ascontiguousarray(np.abs(v_bound), dtype=np.float64)
    sup = np.ones(jac.shape[::2], dtype=np.bool_) if support is None else support
    return jac, vb, np.ascontiguousarray(sup, dtype=np.bool_)


def kinematic_bounds(
    jacobians: np.ndarray, v_bound: np.ndarray, dt: float, support: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample kinematic bounds over one hold period for any |v_j| ≤ v̄_j.

    Args:
        jacobians: (N, 3, n) point Jacobians at the current q [m/rad].
        v_bound: (n,) v̄ [rad/s].
        dt: Hold period [s].
        support: (N, n) bool, joints that can move each point (default: all).

    Returns:
        (dbar, c), both (N, n): d_ij(s) ≤ dbar_ij (axis distance [m], so
        |ẏ_i(s)| ≤ Σ_j dbar_ij|v_j|) and |ÿ_i(s)| ≤ Σ_j c_ij|v_j| [m/rad · rad/s] for s ∈ [0, dt].
    """
    jac, vb, sup = _prepare(jacobians, v_bound, support)
    dbar = np.empty((jac.shape[0], jac.shape[2]))
    c = np.empty_like(dbar)
    _kinematic_all(jac, sup, vb, float(dt), dbar, c)
    return dbar, c


def margin_coefficients(
    jacobians: np.ndarray,
    gradient: np.ndarray,
    v_bound: np.ndarray,
    dt: float,
    hessian_bound: float,
    gradient_bound: float = np.inf,
    dhdt_lipschitz: float = 0.0,
    support: np.ndarray | None = None,
) -> np.ndarray:
    """Coefficients k (N, n) of the sampled-data margin ``(dt/2)·Σ_j k_ij |v_j|``.

    Args:
        jacobians: (N, 3, n) point Jacobians at the current q [m/rad].
        gradient: (N, 3) ∇h at the points [h units / m].
        v_bound: (n,) bound v̄ on |v_j| over the QP's feasible box [rad/s].
        dt: Hold period [s].
        hessian_bound: M_h, Lipschitz constant of ∇h [h units / m²].
        gradient_bound: L_h, global bound on |∇h| (inf when unknown) [h units / m].
        dhdt_lipschitz: L_t, Lipschitz constant of ∂h/∂t in space [h units / (m s)].
        support: (N, n) bool, joints that can move each point (default: all).

    Returns:
        (N, n) nonnegative coefficients [h units / rad] (see the module docstring).
    """
    jac, vb, sup = _prepare(jacobians, v_bound, support)
    grad = np.ascontiguousarray(gradient, dtype=np.float64)
    out = np.empty((jac.shape[0], jac.shape[2]))
    _margin_all(jac, sup, grad, vb, float(dt), float(hessian_bound), float(gradient_bound),
                float(dhdt_lipschitz), out)
    return out


def sampled_data_margin(coefficients: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """Margin (N,) [h units / s] that the CBF rows carry at velocity ``v`` (n,) [rad/s]."""
    return 0.5 * float(dt) * (np.asarray(coefficients) @ np.abs(np.asarray(v, dtype=np.float64)))


def interval_lower_bound(
    h: np.ndarray, hdot: np.ndarray, coefficients: np.ndarray, v: np.ndarray, tau: np.ndarray
) -> np.ndarray:
    """Certified lower bound h + τ·ḣ − τ²/2·Σ_j k_j|v_j| of h(y(t+τ), t+τ), shape (T, N).

    Args:
        h: (N,) h at the samples at τ = 0.
        hdot: (N,) ḣ = ∇h·J·v + ∂h/∂t at τ = 0 [h units / s].
        coefficients: (N, n) from :func:`margin_coefficients` (computed with dt ≥ max τ).
        v: (n,) held joint velocity [rad/s].
        tau: (T,) times into the period [s].
    """
    curv = np.asarray(coefficients) @ np.abs(np.asarray(v, dtype=np.float64))
    tau = np.asarray(tau, dtype=np.float64)[:, None]
    return np.asarray(h)[None] + tau * np.asarray(hdot)[None] - 0.5 * tau**2 * curv[None]


def joint_support(robot, samples, trials: int = 4, seed: int = 0, tol: float = 1e-9) -> np.ndarray:
    """Which joints can move each sample: (N, n) bool, from Jacobians at random configurations.

    A column that is below ``tol`` [m] at every trial configuration is structurally zero
    (the joint does not support the sample's link, or the sample lies on its axis for every
    q); a point that lies on a joint axis only by accident is a measure-zero event for
    configurations drawn uniformly within the joint limits.
    """
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.q_min, dtype=np.float64), np.asarray(robot.q_max, dtype=np.float64)
    lo = np.where(np.isfinite(lo), lo, -np.pi)
    hi = np.where(np.isfinite(hi), hi, np.pi)
    support = None
    for _ in range(trials):
        q = rng.uniform(lo, hi)
        col = np.linalg.norm(np.asarray(robot.jacobians(q, samples)), axis=1) > tol
        support = col if support is None else support | col
    return support
