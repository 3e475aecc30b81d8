"""Building the safety QP from its constraint sources, separately from solving it.

:class:`QPBuilder` owns one preallocated :class:`~psf_gym.filter.base.QPData` for a fixed
layout and constraint list (so the sparsity pattern never changes and solvers can reuse
their workspaces); each call refills bounds, then rows, in place. The objective is

    ½‖v − v_nom‖² + ½ρ_s·s² + p·δ + ½ρ_δ·δ² + ½ρ_σ·σ²,

where the tiny ρ_s, ρ_δ keep H positive definite (s then equals max_j |v_j|/v̄_j at the
optimum; the bias on v is a relative O(ρ_s)), p is the CLF's linear (exact) penalty, and
ρ_σ ≫ 1 makes the relaxed QP least-violating.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

from psf_gym.filter.base import INF, Constraint, FilterContext, QPData, VariableLayout

S_REGULARIZATION = 1e-8
DELTA_REGULARIZATION = 1e-6
SIGMA_PENALTY = 1e6


@nb.njit(cache=True, fastmath=False)
def _violation(A, lower, upper, lo, hi, x):
    worst = -np.inf
    for j in range(x.shape[0]):
        worst = max(worst, lo[j] - x[j], x[j] - hi[j])
    for r in range(A.shape[0]):
        s = 0.0
        for j in range(x.shape[0]):
            s += A[r, j] * x[j]
        worst = max(worst, lower[r] - s, s - upper[r])
    return worst


@nb.njit(cache=True, fastmath=False)
def _lift(v, lo, hi, x, scol, dcol, sigcol, delta):
    n = v.shape[0]
    for j in range(x.shape[0]):
        x[j] = v[j] if j < n else 0.0
    if scol >= 0:
        s = 0.0
        for j in range(n):
            vb = max(abs(lo[j]), abs(hi[j]))
            if vb > 0.0:
                s = max(s, abs(v[j]) / vb)
            elif v[j] != 0.0:
                s = np.inf  # outside a zero box: infeasible anyway
        # a few ulps up so that v̄_j·s ≥ |v_j| survives rounding; s = 1 is exact at the box
        x[scol] = min(s * (1.0 + 1e-15), 1.0) if s <= 1.0 else s
    if dcol >= 0:
        x[dcol] = delta
    if sigcol >= 0:
        x[sigcol] = 0.0


@nb.njit(cache=True, fastmath=False)
def _report(A, lower, v, r0, r1, margin, tol, active):
    for r in range(r0, r1):
        s = -margin[r - r0]
        for j in range(v.shape[0]):
            s += A[r, j] * v[j]
        active[r - r0] = s - lower[r] <= tol * (1.0 + abs(lower[r]))


class QPBuilder:
    """Stacks constraints into one QP over a fixed :class:`VariableLayout`.

    Args:
        layout: Variable layout.
        constraints: Constraint sources; bounds are intersected in order (earlier boxes win
            where boxes are disjoint), then rows are stacked in order.
        clf_penalty: p, linear weight of δ (used when ``layout.clf``).
    """

    def __init__(self, layout: VariableLayout, constraints: Sequence[Constraint],
                 clf_penalty: float = 0.0) -> None:
        self.layout = layout
        self.constraints = list(constraints)
        self.offsets = []
        m = 0
        for c in self.constraints:
            self.offsets.append(m)
            m += c.num_rows(layout)
        self.num_rows = m
        self.qp = QPData.empty(layout, m)
        diag = np.ones(layout.nx)
        if layout.speed:
            diag[layout.s] = S_REGULARIZATION
        if layout.clf:
            diag[layout.delta] = DELTA_REGULARIZATION
            self.qp.f[layout.delta] = clf_penalty
        if layout.relax:
            diag[layout.sigma] = SIGMA_PENALTY
        self.qp.H[np.diag_indices(layout.nx)] = diag
        #: (m, nx) bool: entries of A any call may write (the solvers' fixed pattern).
        self.pattern = np.zeros((m, layout.nx), dtype=bool)
        self._rows = []
        for c, off in zip(self.constraints, self.offsets, strict=True):
            k = c.num_rows(layout)
            self.pattern[off:off + k] = c.pattern(layout)
            if layout.relax and c.relaxable:
                self.qp.A[off:off + k, layout.sigma] = 1.0
            if k:
                self._rows.append((c, off))
        self._x = np.zeros(layout.nx)
        self._cols = (layout.s, layout.delta, layout.sigma)

    def rows_of(self, constraint: Constraint) -> slice:
        """Row range of ``constraint`` in ``qp.A``."""
        i = self.constraints.index(constraint)
        return slice(self.offsets[i], self.offsets[i] + constraint.num_rows(self.layout))

    def build(self, ctx: FilterContext, v_nominal: np.ndarray) -> QPData:
        """Refill the QP for this call in place and return it."""
        qp = self.qp
        qp.lo.fill(-INF)
        qp.hi.fill(INF)
        if self.layout.relax:
            qp.lo[self.layout.sigma] = 0.0
        for c in self.constraints:
            c.fill_bounds(ctx, qp)
        for c, off in self._rows:
            c.fill(ctx, qp, off)
        np.negative(v_nominal, out=qp.f[:self.layout.n])
        return qp

    @property
    def lift_target(self) -> tuple[tuple[int, int, int], np.ndarray]:
        """((s, δ, σ) columns, the shared variable buffer) that :meth:`lift` writes, for
        compiled callers that lift many candidates themselves (``SampleCBF.scan``)."""
        return self._cols, self._x

    def lift(self, v: np.ndarray, delta: float = 0.0) -> np.ndarray:
        """Variables [v | s | δ | σ=0] of a joint velocity, s = max_j |v_j|/v̄_j (shared buffer)."""
        qp = self.qp
        _lift(v, qp.lo, qp.hi, self._x, *self._cols, delta)
        return self._x

    def violation(self, x: np.ndarray) -> float:
        """Largest violation of any bound or row at x; ≤ 0 means feasible."""
        qp = self.qp
        return float(_violation(qp.A, qp.lower, qp.upper, qp.lo, qp.hi, x))

    def row_violation(self, x: np.ndarray, rows: slice) -> float:
        """Largest violation of rows ``rows`` only (bounds ignored)."""
        qp = self.qp
        r = rows
        return float(_violation(qp.A[r], qp.lower[r], qp.upper[r], np.full(x.shape, -np.inf),
                                np.full(x.shape, np.inf), x))

    def report(self, v: np.ndarray, rows: slice, margin: np.ndarray, tol: float,
               active: np.ndarray) -> None:
        """Write which of ``rows`` are active at v (slack ≤ tol·(1 + |lower|)) given their
        margins at v (the s column is not used)."""
        qp = self.qp
        _report(qp.A, qp.lower, v, rows.start, rows.stop, margin, tol, active)
