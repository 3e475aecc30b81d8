"""Box and speed-scale constraint sources of the safety QP: velocity limits, the nominal
speed box the margin is sized for, joint limits as CBFs, and the speed scale s.

Each is a :class:`~psf_gym.filter.base.Constraint` whose hot-path ``fill``/``fill_bounds`` is
one compiled kernel writing into the preallocated QP; the per-sample CBF rows are in
:mod:`.constraints`.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym.filter.base import BoxConstraint, Constraint, FilterContext, QPData, VariableLayout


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


__all__ = ["JointPositionLimit", "NominalSpeedBox", "SpeedScale", "VelocityLimit"]
