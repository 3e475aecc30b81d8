"""Constraint sources of the safety QP: CBF rows per sample, joint limits, velocity bounds.

Each is a :class:`~psf_gym.filter.base.Constraint` (``compute -> Inequality(G, h)``) whose
hot-path ``fill``/``fill_bounds`` is one compiled kernel writing into the preallocated QP.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym.filter.base import (
    INF,
    BoxConstraint,
    Constraint,
    FilterContext,
    QPData,
    VariableLayout,
)
from psf_gym.filter.certify import _certify, exact_violation
from psf_gym.filter.margin_kernels import (
    acceleration_all,
    axis_distances,
    candidate_all,
    coefficients_all,
    gradient_norms,
    grown_all,
)


class VelocityLimit(BoxConstraint):
    """|v_j| ≤ v_max_j [rad/s]."""

    def __init__(self, v_max: np.ndarray) -> None:
        self.v_max = np.ascontiguousarray(v_max, dtype=np.float64)
        self._neg = -self.v_max

    def bounds(self, ctx: FilterContext) -> tuple[np.ndarray, np.ndarray]:
        return self._neg, self.v_max


@nb.njit(cache=True, fastmath=False)
def _speed_box(lo, hi, v_nom, floor, v_max):
    for j in range(v_nom.shape[0]):
        b = min(max(abs(v_nom[j]), floor[j]), v_max[j])
        a = max(lo[j], min(-b, hi[j]))
        lo[j], hi[j] = a, min(hi[j], max(b, a))


class NominalSpeedBox(BoxConstraint):
    """|v_j| ≤ v̄_j = min(v_max,j, max(|v_nom,j|, floor·v_max,j)): the box the margin is sized for.

    The margin's curvature terms are quadratic in the speed but enter the QP linearly in
    the speed scale s (|v_j| ≤ s·v̄_j), i.e. they are exact at the box's corner. Sizing the
    box to the command rather than to v_max keeps a slow command's margin small; the floor
    still lets the QP use joints the command leaves idle (to slide along obstacles).
    """

    def __init__(self, v_max: np.ndarray, floor: float) -> None:
        self.v_max = np.ascontiguousarray(v_max, dtype=np.float64)
        self.set_floor(floor)

    def set_floor(self, fraction: float) -> None:
        """Set the floor to ``fraction``·v_max (the filter widens it to escape)."""
        self.fraction = float(fraction)
        self.floor = self.v_max * self.fraction

    def bounds(self, ctx: FilterContext) -> tuple[np.ndarray, np.ndarray]:
        b = np.minimum(np.maximum(np.abs(ctx.v_nominal), self.floor), self.v_max)
        return -b, b

    def fill_bounds(self, ctx: FilterContext, qp: QPData) -> None:
        _speed_box(qp.lo, qp.hi, ctx.v_nominal, self.floor, self.v_max)


@nb.njit(cache=True, fastmath=False)
def _joint_box(lo, hi, q, q_min, q_max, alpha, v_max):
    for j in range(q.shape[0]):
        new_lo = min(alpha * (q_min[j] - q[j]), v_max[j])
        new_hi = max(alpha * (q_max[j] - q[j]), -v_max[j])
        a = max(lo[j], min(new_lo, hi[j]))
        lo[j], hi[j] = a, min(hi[j], max(new_hi, a))


class JointPositionLimit(BoxConstraint):
    """Joint limits as CBFs: v ≥ −α_q(q − q_min), v ≤ α_q(q_max − q).

    The joint model q(t+τ) = q + τv is linear, so with α_q·dt ≤ 1 the bound at τ = dt
    (q + dt·v ∈ [q_min, q_max] for α_q = 1/dt) holds on the whole hold period. A joint
    already outside its range is driven back as fast as the boxes before this one allow.
    """

    def __init__(self, q_min: np.ndarray, q_max: np.ndarray, alpha: float, v_max: np.ndarray):
        self.q_min = np.ascontiguousarray(q_min, dtype=np.float64)
        self.q_max = np.ascontiguousarray(q_max, dtype=np.float64)
        self.alpha = float(alpha)
        self.v_max = np.ascontiguousarray(v_max, dtype=np.float64)

    def bounds(self, ctx: FilterContext) -> tuple[np.ndarray, np.ndarray]:
        lo = np.minimum(self.alpha * (self.q_min - ctx.q), self.v_max)
        hi = np.maximum(self.alpha * (self.q_max - ctx.q), -self.v_max)
        return lo, hi

    def fill_bounds(self, ctx: FilterContext, qp: QPData) -> None:
        _joint_box(qp.lo, qp.hi, ctx.q, self.q_min, self.q_max, self.alpha, self.v_max)


@nb.njit(cache=True, fastmath=False)
def _speed_rows(A, lower, upper, lo, hi, row, scol):
    n = scol  # v occupies the columns before s
    for j in range(n):
        vb = max(abs(lo[j]), abs(hi[j]))
        A[row + j, j], A[row + j, scol] = 1.0, -vb
        lower[row + j], upper[row + j] = -1e30, 0.0
        A[row + n + j, j], A[row + n + j, scol] = 1.0, vb
        lower[row + n + j], upper[row + n + j] = 0.0, 1e30


class SpeedScale(Constraint):
    """The speed scale s ∈ [0, 1] with −s·v̄_j ≤ v_j ≤ s·v̄_j, v̄_j = max(|lo_j|, |hi_j|).

    Must come after every box on v. The margin rows charge (dt/2)·K̄_i·s, K̄_i = Σ_j k_ij v̄_j,
    which bounds (dt/2)·Σ_j k_ij |v_j| and vanishes at v = 0.
    """

    def num_rows(self, layout: VariableLayout) -> int:
        return 2 * layout.n if layout.speed else 0

    def fill(self, ctx: FilterContext, qp: QPData, row: int) -> None:
        _speed_rows(qp.A, qp.lower, qp.upper, qp.lo, qp.hi, row, qp.layout.s)

    def fill_bounds(self, ctx: FilterContext, qp: QPData) -> None:
        s = qp.layout.s
        qp.lo[s], qp.hi[s] = 0.0, 1.0

    def pattern(self, layout: VariableLayout) -> np.ndarray:
        p = np.zeros((self.num_rows(layout), layout.nx), dtype=bool)
        n = layout.n
        p[np.arange(n), np.arange(n)] = p[n + np.arange(n), np.arange(n)] = True
        p[:, layout.s] = True
        return p


@nb.njit(cache=True, fastmath=False)
def _cbf_rows(value, gradient, dhdt, jac, alpha, eps0, support, dt, hess, grad_bound,
              dhdt_lip, const, v_lo, v_hi, v_ref, A, lower, upper, row, scol, dbar, c,
              secant, nominal):
    m, n = jac.shape[0], jac.shape[2]
    vb = np.empty(n)
    s_ref = 0.0
    for j in range(n):
        vb[j] = max(abs(v_lo[j]), abs(v_hi[j]))
        if v_ref.shape[0] == n and vb[j] > 0.0:
            s_ref = max(s_ref, abs(v_ref[j]) / vb[j])
    for i in range(m):
        r = row + i
        g2 = 0.0
        for j in range(n):
            g = gradient[i, 0] * jac[i, 0, j] + gradient[i, 1] * jac[i, 1, j] \
                + gradient[i, 2] * jac[i, 2, j]
            A[r, j] = g
            g2 += g * g
        lower[r] = -alpha[i] * value[i] - dhdt[i] + eps0 * g2 + const
        upper[r] = 1e30
    if scol < 0:
        return
    gnorm, k = np.empty(m), np.empty((m, n))
    gradient_norms(gradient, gnorm)
    axis_distances(jac, k)  # k holds the axis distances until coefficients_all
    grown_all(k, support, vb, dt, dbar)
    acceleration_all(dbar, support, vb, c)
    coefficients_all(dbar, c, gnorm, vb, dt, hess, grad_bound, dhdt_lip, k)
    for i in range(m):
        total = 0.0
        for j in range(n):
            total += k[i, j] * vb[j]
        secant[i] = 0.5 * dt * total
    if s_ref > 0.0:
        # K(v) grows ~s² along v_ref, so K(v_ref)/s_ref per unit s is exact at v_ref
        candidate_all(jac, support, dbar, gnorm, v_ref, dt, hess, grad_bound, dhdt_lip,
                      nominal)
        for i in range(m):
            nominal[i] = 0.5 * dt * nominal[i] / s_ref
    else:  # with no nominal speed there is no reference: the secant is the only choice
        nominal[:] = secant
    for i in range(m):
        A[row + i, scol] = -nominal[i]


@nb.njit(cache=True, fastmath=False)
def _reference_rows(A, r0, scol, jac, gradient, support, dbar, dt, hess, grad_bound, dhdt_lip,
                    v_ref, lo, hi):
    """Raise each row's s coefficient to (dt/2)·K_i(v_ref)/s(v_ref) (never lower it)."""
    n = jac.shape[2]
    s_ref = 0.0
    for j in range(n):
        vb = max(abs(lo[j]), abs(hi[j]))
        if vb > 0.0:
            s_ref = max(s_ref, abs(v_ref[j]) / vb)
    if s_ref <= 0.0:
        return
    m = jac.shape[0]
    gn, k = np.empty(m), np.empty(m)
    gradient_norms(gradient, gn)
    candidate_all(jac, support, dbar, gn, v_ref, dt, hess, grad_bound, dhdt_lip, k)
    for i in range(m):
        A[r0 + i, scol] = min(A[r0 + i, scol], -0.5 * dt * k[i] / s_ref)


class SampleCBF(Constraint):
    """One CBF row per movable sample:

    ``∇h(y_i)ᵀJ_i v + ∂h/∂t(y_i) ≥ −α_i h(y_i) + ε₀‖∇h(y_i)ᵀJ_i‖² + (dt/2)(K̄_i·s + C)``

    with s the speed scale (:class:`SpeedScale`), only when ``dt`` is set. Two choices of the
    s coefficient K̄_i: the rigorous secant Σ_j k_ij v̄_j of :mod:`psf_gym.filter.margin`
    (``use_secant``), valid for every v in the box, and the default "nominal" one,
    K_i(v_nom)/s(v_nom), exact at v_nom and far tighter (it replaces the ℓ1 speed bound by
    |J_i v_nom|) but not valid everywhere: a velocity found with it is certified by
    :meth:`verify` with the exact bound K_i(v) at that velocity
    (:func:`~psf_gym.filter.margin.candidate_curvature`), else the filter re-solves with
    the secant rows. M_h and L_h may be per row (local bounds, see
    :mod:`psf_gym.filter.local_bounds`). The ISSf term ε₀‖·‖² (seed paper, section
    IV.A) tightens the row against state uncertainty; C bounds |∂²h/∂t²| for a field not
    affine in time.

    Args:
        alpha: (M,) class-K gains α_i [1/s].
        robustness: ε₀ ≥ 0.
        dt: Hold period [s], or None for the continuous-time condition.
        support: (M, n) bool, joints that can move each sample.
        d2hdt2_bound: C [h units / s²].
    """

    relaxable = True

    def __init__(self, alpha: np.ndarray, robustness: float, dt: float | None,
                 support: np.ndarray, d2hdt2_bound: float = 0.0) -> None:
        self.alpha = np.ascontiguousarray(alpha, dtype=np.float64)
        self.robustness = float(robustness)
        self.dt = dt
        self.const = 0.5 * dt * float(d2hdt2_bound) if dt is not None else 0.0
        self.support = np.ascontiguousarray(support, dtype=np.bool_)
        m, n = self.support.shape
        #: Per call: grown axis distances and acceleration coefficients (M, n), and the
        #: s-column coefficients of the rigorous secant and of the nominal-exact rows (M,).
        self.dbar, self.c = np.zeros((m, n)), np.zeros((m, n))
        self.secant, self.nominal = np.zeros(m), np.zeros(m)

    def num_rows(self, layout: VariableLayout) -> int:
        return self.alpha.shape[0]

    def fill(self, ctx: FilterContext, qp: QPData, row: int) -> None:
        lay = qp.layout
        scol = lay.s if self.dt is not None else -1
        _cbf_rows(ctx.value, ctx.gradient, ctx.dhdt, ctx.jacobians, self.alpha,
                  self.robustness, self.support, self.dt or 0.0, *self._per_row(ctx),
                  float(ctx.dhdt_lipschitz), self.const, qp.lo,
                  qp.hi, ctx.v_nominal if ctx.v_nominal is not None else qp.lo[:0],
                  qp.A, qp.lower, qp.upper, row, scol, self.dbar, self.c, self.secant,
                  self.nominal)

    def use_secant(self, qp: QPData, row: int) -> None:
        """Switch the rows' s column to the rigorous secant coefficients."""
        if qp.layout.speed and self.dt is not None:
            qp.A[row:row + self.secant.shape[0], qp.layout.s] = -self.secant

    def use_reference(self, ctx: FilterContext, qp: QPData, row: int, v_ref: np.ndarray,
                      reset: bool = False) -> None:
        """Set the rows' s column to the margin exact at ``v_ref`` per unit s (raised only,
        unless ``reset``: then it starts from 0); :meth:`verify` still certifies."""
        if not (qp.layout.speed and self.dt is not None):
            return
        scol = qp.layout.s
        if reset:
            qp.A[row:row + self.secant.shape[0], scol] = 0.0
        _reference_rows(qp.A, row, scol, ctx.jacobians, ctx.gradient, self.support, self.dbar,
                        self.dt, *self._per_row(ctx), float(ctx.dhdt_lipschitz),
                        np.ascontiguousarray(v_ref[:qp.layout.n]), qp.lo, qp.hi)

    def verify(self, ctx: FilterContext, qp: QPData, row: int, x: np.ndarray,
               margin: np.ndarray) -> float:
        """Largest violation at x of every bound and row of ``qp``, with the exact margin
        (dt/2)·K_i(v) on these rows (written to ``margin``); ≤ 0 certifies x."""
        scol = qp.layout.s if (qp.layout.speed and self.dt is not None) else -1
        return float(exact_violation(
            qp.A, qp.lower, qp.upper, qp.lo, qp.hi, x, row, row + self.secant.shape[0], scol,
            ctx.jacobians, ctx.gradient, self.support, self.dbar, self.dt or 0.0,
            *self._per_row(ctx), float(ctx.dhdt_lipschitz), margin))

    def certify(self, ctx: FilterContext, qp: QPData, row: int, x: np.ndarray,
                margin: np.ndarray, v_out: np.ndarray) -> float:
        """:meth:`verify` in one compiled call that also writes ``v_out`` (n,) = x's v
        clipped to the box; inf (``margin`` untouched) if x is not finite."""
        scol = qp.layout.s if (qp.layout.speed and self.dt is not None) else -1
        hess, grad = self._per_row(ctx)
        return float(_certify(
            qp.A, qp.lower, qp.upper, qp.lo, qp.hi, x, row, row + self.secant.shape[0], scol,
            ctx.jacobians, ctx.gradient, self.support, self.dbar, self.dt or 0.0, hess, grad,
            float(ctx.dhdt_lipschitz), margin, v_out))

    def _per_row(self, ctx: FilterContext) -> tuple[np.ndarray, np.ndarray]:
        """(M_h, L_h) per row (M,): ctx may hold scalars (global) or (M,) local bounds."""
        hb, gb = ctx.hessian_bound, ctx.gradient_bound
        if type(hb) is np.ndarray and type(gb) is np.ndarray and hb.ndim == gb.ndim == 1:
            return hb, gb  # the filter's local bounds: already (M,) float64, contiguous
        m = self.alpha.shape[0]
        out = []
        for x in (ctx.hessian_bound, ctx.gradient_bound):
            a = np.asarray(x, dtype=np.float64)
            out.append(np.full(m, float(a)) if a.ndim == 0 else np.ascontiguousarray(a))
        return out[0], out[1]

    def pattern(self, layout: VariableLayout) -> np.ndarray:
        p = np.zeros((self.num_rows(layout), layout.nx), dtype=bool)
        p[:, :layout.n] = True
        if layout.speed and self.dt is not None:
            p[:, layout.s] = True
        if layout.relax:
            p[:, layout.sigma] = True
        return p


__all__ = ["INF", "JointPositionLimit", "NominalSpeedBox", "SampleCBF", "SpeedScale",
           "VelocityLimit"]
