"""The constraint interface of the safety QP: variable layout, context, QP buffers, ABCs.

Mink style: every source of rows or bounds is a small :class:`Constraint` whose
:meth:`Constraint.compute` returns an :class:`Inequality` ``G x ≤ h`` over the QP variables
x = [v | s | δ | σ] (see :class:`VariableLayout`). The filter's hot path does not allocate:
:class:`~psf_gym.filter.qp.QPBuilder` calls :meth:`Constraint.fill_bounds` to intersect
bounds on the variables, then :meth:`Constraint.fill` to write two-sided rows
``lower ≤ A x ≤ upper`` straight into its preallocated :class:`QPData`; ``compute`` is the
same data in the one-sided form.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numba as nb
import numpy as np

INF = 1e30  # what both solvers read as "no bound"


class Inequality(NamedTuple):
    """Linear inequality ``G x ≤ h``: G (m, nx), h (m,)."""

    G: np.ndarray
    h: np.ndarray


class VariableLayout(NamedTuple):
    """Column layout of the QP variables x = [v (n) | s (speed) | δ (clf) | σ (relax)].

    v: joint velocity [rad/s]. s ∈ [0, 1]: speed scale with |v_j| ≤ s·v̄_j that carries the
    sampled-data margin (present with dt). δ ≥ 0: CLF slack (present with a CLF). σ ≥ 0:
    common CBF-row slack of the relaxed fallback QP.
    """

    n: int
    speed: int = 0
    clf: int = 0
    relax: int = 0

    @property
    def nx(self) -> int:
        return self.n + self.speed + self.clf + self.relax

    @property
    def s(self) -> int:
        """Column of s, or -1."""
        return self.n if self.speed else -1

    @property
    def delta(self) -> int:
        """Column of δ, or -1."""
        return self.n + self.speed if self.clf else -1

    @property
    def sigma(self) -> int:
        """Column of σ, or -1."""
        return self.n + self.speed + self.clf if self.relax else -1


class FilterContext(NamedTuple):
    """Everything a constraint may read at one filter call (movable samples only).

    Attributes:
        q: (n,) joint positions [rad].
        value: (M,) h at the samples.
        gradient: (M, 3) ∇h [h units / m].
        dhdt: (M,) ∂h/∂t as the CBF rows use it [h units / s].
        jacobians: (M, 3, n) point Jacobians [m/rad].
        hessian_bound: M_h [h units / m²]; gradient_bound: L_h (inf when unknown);
            dhdt_lipschitz: L_t [h units / (m s)].
        ee_position: (3,) end-effector position [m] or None; ee_jacobian: (3, n) or None.
        ee_target: (3,) desired end-effector position [m], or None (CLF off this call).
        v_nominal: (n,) nominal joint velocity [rad/s].
    """

    q: np.ndarray
    value: np.ndarray
    gradient: np.ndarray
    dhdt: np.ndarray
    jacobians: np.ndarray
    hessian_bound: float = 0.0
    gradient_bound: float = np.inf
    dhdt_lipschitz: float = 0.0
    ee_position: np.ndarray | None = None
    ee_jacobian: np.ndarray | None = None
    ee_target: np.ndarray | None = None
    v_nominal: np.ndarray | None = None


class QPData(NamedTuple):
    """Preallocated QP ``min ½xᵀHx + fᵀx`` s.t. ``lo ≤ x ≤ hi``, ``lower ≤ A x ≤ upper``.

    ``lo``/``lower`` are views into one array ``blower = [lo; lower]`` (likewise ``bupper``),
    the layout DAQP and the stacked OSQP matrix ``[I; A]`` read without copying.
    """

    layout: VariableLayout
    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    blower: np.ndarray
    bupper: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    def __reduce__(self):
        # lo/lower (hi/upper) must stay views of blower (bupper) after unpickling: the
        # builders write the views and the solvers read the stacked arrays
        return _qp_from_stacked, (self.layout, self.H, self.f, self.A, self.blower, self.bupper)

    @classmethod
    def empty(cls, layout: VariableLayout, m: int) -> QPData:
        nx = layout.nx
        blower = np.full(nx + m, -INF)
        bupper = np.full(nx + m, INF)
        return cls(layout, np.zeros((nx, nx)), np.zeros(nx), np.zeros((m, nx)), blower, bupper,
                   blower[:nx], bupper[:nx], blower[nx:], bupper[nx:])


def _qp_from_stacked(layout, H, f, A, blower, bupper) -> QPData:
    nx = layout.nx
    return QPData(layout, H, f, A, blower, bupper, blower[:nx], bupper[:nx], blower[nx:],
                  bupper[nx:])


class Constraint(ABC):
    """A source of QP rows and/or variable bounds."""

    #: Rows that the relaxed fallback QP may violate by the common slack σ.
    relaxable: bool = False

    @abstractmethod
    def num_rows(self, layout: VariableLayout) -> int:
        """Number of two-sided rows this constraint writes."""

    def fill(self, ctx: FilterContext, qp: QPData, row: int) -> None:  # noqa: B027
        """Write rows ``row : row + num_rows`` of ``qp.A``/``qp.lower``/``qp.upper``.

        Called after every constraint's :meth:`fill_bounds`, so it may read the final
        variable bounds. Entries it never writes keep their value (e.g. the σ column).
        """

    def fill_bounds(self, ctx: FilterContext, qp: QPData) -> None:  # noqa: B027
        """Intersect ``qp.lo``/``qp.hi`` with this constraint's variable bounds."""

    def pattern(self, layout: VariableLayout) -> np.ndarray:
        """(num_rows, nx) bool: entries of its rows that may be nonzero (default: all)."""
        return np.ones((self.num_rows(layout), layout.nx), dtype=bool)

    def compute(self, ctx: FilterContext, layout: VariableLayout) -> Inequality:
        """This constraint alone as ``G x ≤ h`` (allocating; for tests and extensions)."""
        m = self.num_rows(layout)
        qp = QPData.empty(layout, m)
        self.fill_bounds(ctx, qp)
        if m:
            self.fill(ctx, qp, 0)
        eye = np.eye(layout.nx)
        blocks = [(qp.A, qp.upper, 1.0), (qp.A, qp.lower, -1.0), (eye, qp.hi, 1.0),
                  (eye, qp.lo, -1.0)]
        G, h = [], []
        for mat, bound, sign in blocks:
            keep = np.abs(bound) < INF
            G.append(sign * mat[keep])
            h.append(sign * bound[keep])
        return Inequality(np.concatenate(G), np.concatenate(h))


@nb.njit(cache=True, fastmath=False)
def intersect_box(lo, hi, new_lo, new_hi):
    """Intersect [lo, hi] with [new_lo, new_hi] in place, never emptying it.

    Where the boxes are disjoint the result is the point of [lo, hi] nearest the new box.
    """
    for j in range(new_lo.shape[0]):
        a = max(lo[j], min(new_lo[j], hi[j]))
        b = min(hi[j], max(new_hi[j], a))
        lo[j], hi[j] = a, b


class BoxConstraint(Constraint):
    """Bounds ``lower(ctx) ≤ v ≤ upper(ctx)`` on the joint velocities only.

    The intersection with the bounds set before never empties the box: where they are
    disjoint, the earlier (higher-priority) box wins at its nearest point.
    """

    def num_rows(self, layout: VariableLayout) -> int:
        return 0

    @abstractmethod
    def bounds(self, ctx: FilterContext) -> tuple[np.ndarray, np.ndarray]:
        """(lower (n,), upper (n,)) on v [rad/s]."""

    def fill_bounds(self, ctx: FilterContext, qp: QPData) -> None:
        lo, hi = self.bounds(ctx)
        intersect_box(qp.lo, qp.hi, lo, hi)
