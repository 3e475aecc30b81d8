"""Soft end-effector CLF (seed paper, Remark 1): bias the safe velocity toward a target.

V(x) = ½‖x − x_d‖² with x the end-effector position; the row

    V̇ = (x − x_d)ᵀ J_ee v ≤ −γ·V + δ,   δ ≥ 0,

adds one slack δ ≥ 0 that the objective penalises by p·δ. The CLF is not needed for safety,
so it never makes the QP infeasible (δ absorbs it); with ``ee_target=None`` the row is
vacuous and δ is pinned to 0. The penalty is linear (p·δ, as in the seed paper) and hence
exact: when the CLF row is compatible with the safety rows and p exceeds its multiplier, the
optimum has δ = 0, i.e. V decays at least at rate γ — a quadratic penalty would let the pull
fade as V → 0.
"""

from __future__ import annotations

import numpy as np

from psf_gym.filter.base import INF, Constraint, FilterContext, QPData, VariableLayout


class EndEffectorCLF(Constraint):
    """The soft CLF row over [v | s | δ].

    Args:
        gain: γ > 0 [1/s], the requested exponential decay rate of V.
        penalty: p > 0, weight of p·δ in the objective [(rad/s)² per m²/s].
    """

    def __init__(self, gain: float, penalty: float) -> None:
        self.gain = float(gain)
        self.penalty = float(penalty)

    def num_rows(self, layout: VariableLayout) -> int:
        return layout.clf

    def pattern(self, layout: VariableLayout) -> np.ndarray:
        p = np.zeros((self.num_rows(layout), layout.nx), dtype=bool)
        p[:, :layout.n] = True
        p[:, layout.delta] = True
        return p

    def fill(self, ctx: FilterContext, qp: QPData, row: int) -> None:
        lay = qp.layout
        a = qp.A[row]
        if ctx.ee_target is None:
            a[:] = 0.0
            qp.lower[row], qp.upper[row] = -INF, INF
            return
        err = ctx.ee_position - ctx.ee_target
        a[:lay.n] = err @ ctx.ee_jacobian
        a[lay.delta] = -1.0
        qp.lower[row] = -INF
        qp.upper[row] = -self.gain * 0.5 * float(err @ err)

    def fill_bounds(self, ctx: FilterContext, qp: QPData) -> None:
        d = qp.layout.delta
        qp.lo[d] = 0.0
        qp.hi[d] = 0.0 if ctx.ee_target is None else INF

    def value(self, ctx: FilterContext) -> float:
        """V = ½‖x − x_d‖² [m²] (0 when there is no target)."""
        if ctx.ee_target is None:
            return 0.0
        err = np.asarray(ctx.ee_position) - np.asarray(ctx.ee_target)
        return 0.5 * float(err @ err)
