"""The per-sample CBF rows of the safety QP (:class:`SampleCBF`), with their sampled-data margin.

A :class:`~psf_gym.filter.base.Constraint` (``compute -> Inequality(G, h)``) whose hot-path
``fill`` is one compiled kernel writing into the preallocated QP. The box constraints (joint
and velocity limits, the speed scale) are in :mod:`.limits`.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym.filter.base import (
    INF,
    Constraint,
    FilterContext,
    QPData,
    VariableLayout,
)
from psf_gym.filter.certify import _certify, exact_violation, scan_line
from psf_gym.filter.margin_kernels import (
    acceleration_all,
    axis_distances,
    candidate_all,
    coefficients_all,
    gradient_norms,
    grown_all,
)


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

    def scan(self, ctx: FilterContext, qp: QPData, row: int, base: np.ndarray,
             direction: np.ndarray, steps: np.ndarray, cols: tuple[int, int, int],
             x: np.ndarray, margin: np.ndarray, tol: float, v_out: np.ndarray) -> int:
        """First step λ of ``steps`` whose v = base + λ·direction (n,) lies in the box and
        :meth:`verify` certifies (violation ≤ ``tol``), in one compiled call.

        Stops at the first v outside the box (the steps grow). ``cols`` and ``x`` are the
        builder's lift columns (s, δ, σ) and buffer. Returns the index of that step (v
        clipped to the box in ``v_out``), or -1.
        """
        scol = qp.layout.s if (qp.layout.speed and self.dt is not None) else -1
        hess, grad = self._per_row(ctx)
        return int(scan_line(
            base, direction, steps, qp.A, qp.lower, qp.upper, qp.lo, qp.hi, x, *cols, row,
            row + self.secant.shape[0], scol, ctx.jacobians, ctx.gradient, self.support,
            self.dbar, self.dt or 0.0, hess, grad, float(ctx.dhdt_lipschitz), margin, tol,
            v_out))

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


__all__ = ["INF", "SampleCBF"]
