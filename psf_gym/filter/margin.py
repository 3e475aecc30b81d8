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
  nilpotent matrix B, hence d(s) ≤ exp(B·dt)·d(0) exactly as a finite sum
  (:func:`~psf_gym.filter.margin_kernels.grown_all`).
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

import numpy as np

from psf_gym.filter.margin_kernels import (
    _kinematic_all,
    _margin_all,
    candidate_all,
    candidate_curvature,
    curvature_at,
    reach_all,
)

__all__ = ["candidate_all", "candidate_curvature", "curvature_at", "interval_lower_bound",
           "joint_support", "kinematic_bounds", "margin_coefficients", "reach_all",
           "sampled_data_margin"]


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
