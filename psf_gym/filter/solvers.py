"""QP backends behind one small interface: DAQP (default) and OSQP, through their own APIs.

Both solve ``min ½xᵀHx + fᵀx`` s.t. ``lo ≤ x ≤ hi``, ``lower ≤ A x ≤ upper`` from a
:class:`~psf_gym.filter.constraints.QPData` whose layout never changes, so each keeps one
workspace: ``daqp.Model`` is set up once and updated (its active set warm-starts the next
solve), ``osqp.OSQP`` is set up once on the fixed pattern of the stacked matrix ``[I; A]``
(explicit zeros kept) and updated with new values, warm-started from the last solution.
"""

from __future__ import annotations

import enum
import time
from abc import ABC, abstractmethod
from typing import ClassVar, NamedTuple

import numpy as np

from psf_gym.errors import SolverError, UnknownOptionError
from psf_gym.filter.base import QPData


class SolveStatus(enum.Enum):
    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


class SolveOutput(NamedTuple):
    """x (nx,) (meaningful only when OPTIMAL), status, iterations, wall time [s]."""

    x: np.ndarray
    status: SolveStatus
    iterations: int
    time: float


class QPSolver(ABC):
    """One backend bound to the fixed layout of ``template``.

    Args:
        template: The QP whose layout every later call keeps.
        pattern: (m, nx) bool, entries of A that may ever be nonzero (default: all).
        options: Backend settings overriding the defaults.
    """

    name: str = ""

    def __init__(self, template: QPData, pattern: np.ndarray | None = None, **options) -> None:
        self.template = template
        self.pattern = np.ones(template.A.shape, dtype=bool) if pattern is None else pattern
        self.options = options

    @abstractmethod
    def solve(self, qp: QPData) -> SolveOutput:
        """Solve ``qp`` (same layout and pattern as the template)."""

    def _import(self) -> None:  # noqa: B027 (a backend without modules has nothing to bind)
        """Bind the backend modules (after construction and after unpickling)."""

    # Backend modules and native solver objects do not pickle: drop them, rebind the modules
    # on load and let the next solve set the solver up again (vectorised envs pickle this).
    def __getstate__(self) -> dict:
        state = {k: v for k, v in self.__dict__.items() if k not in ("_daqp", "_osqp", "_sp")}
        for k in ("_model", "_solver"):
            if k in state:
                state[k] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._import()


class DaqpSolver(QPSolver):
    """Dense dual active-set solver DAQP (``daqp.Model``: set up once, then updated).

    Tolerances are tightened from DAQP's defaults (primal 1e-6) to 1e-10 so that inactive
    rows hold to that accuracy and the result agrees with OSQP to 1e-6.
    """

    name = "daqp"
    DEFAULTS: ClassVar[dict] = {"primal_tol": 1e-10, "dual_tol": 1e-12, "iter_limit": 2000}

    def __init__(self, template: QPData, pattern: np.ndarray | None = None, **options) -> None:
        super().__init__(template, pattern, **options)
        self._import()
        self._model = None
        self._settings = {**self.DEFAULTS, **options}
        self._sense = np.zeros(template.blower.shape[0], dtype=np.int32)

    def _import(self) -> None:
        import daqp

        self._daqp = daqp

    def _setup(self, qp: QPData) -> None:
        model = self._daqp.Model()
        flag, _ = model.setup(qp.H, qp.f, qp.A, qp.bupper, qp.blower, self._sense)
        if flag < 0:
            raise SolverError(f"DAQP setup failed with exit flag {flag}")
        settings = model.settings
        settings.update(self._settings)
        model.settings = settings
        self._model = model

    def solve(self, qp: QPData) -> SolveOutput:
        t0 = time.perf_counter()
        try:
            if self._model is None:
                self._setup(qp)
            else:
                self._model.update(f=qp.f, A=qp.A, bupper=qp.bupper, blower=qp.blower)
            x, _, flag, info = self._model.solve()
        except Exception:  # a backend error must not escape an environment step
            self._model = None
            return SolveOutput(self.template.f, SolveStatus.FAILED, 0, time.perf_counter() - t0)
        elapsed = time.perf_counter() - t0
        if flag >= 1:
            status = SolveStatus.OPTIMAL
        elif flag == -1:
            status = SolveStatus.INFEASIBLE
        else:
            status = SolveStatus.FAILED
            self._model = None  # cycling or a stale active set: start fresh next time
        return SolveOutput(np.asarray(x), status, int(info.get("iterations", 0)), elapsed)


class OsqpSolver(QPSolver):
    """Operator-splitting solver OSQP (the seed paper's), polished.

    ADMM converges only linearly, and at 1e-10 it can run into its iteration cap on a
    degenerate QP (more active rows than variables); 1e-7 followed by polishing (an exact
    solve on the guessed active set) returns DAQP's solution to ~1e-16 on the test set.
    """

    name = "osqp"
    DEFAULTS: ClassVar[dict] = {
        "eps_abs": 1e-7, "eps_rel": 1e-7, "eps_prim_inf": 1e-9, "eps_dual_inf": 1e-9,
        "max_iter": 200000, "polishing": True, "polish_refine_iter": 10,
        "warm_starting": True, "verbose": False, "adaptive_rho": True}

    def __init__(self, template: QPData, pattern: np.ndarray | None = None, **options) -> None:
        super().__init__(template, pattern, **options)
        self._import()
        self._settings = {**self.DEFAULTS, **options}
        nx, m = template.layout.nx, template.A.shape[0]
        # Structural pattern of [I; A] (anything a fill may write), explicit zeros kept.
        pattern = np.vstack([np.eye(nx, dtype=bool), self.pattern])
        cols, rows = np.nonzero(pattern.T)  # column-major: CSC data order
        self._take = rows * nx + cols  # flat index into the C-ordered (nx+m, nx) stack
        self._stack = np.zeros((nx + m, nx))
        self._stack[:nx] = np.eye(nx)
        self._indptr = np.concatenate([[0], np.cumsum(pattern.sum(axis=0))])
        self._indices = rows
        self._solver = None
        self._P = self._sp.csc_matrix(np.triu(template.H))

    def _import(self) -> None:
        import osqp
        import scipy.sparse as sp

        self._osqp, self._sp = osqp, sp

    def _matrix_values(self, qp: QPData) -> np.ndarray:
        self._stack[self._stack.shape[1]:] = qp.A
        return np.take(self._stack, self._take)

    def _setup(self, qp: QPData) -> None:
        nx = qp.layout.nx
        data = self._matrix_values(qp)
        A = self._sp.csc_matrix((data, self._indices, self._indptr), shape=(nx + qp.A.shape[0], nx))
        solver = self._osqp.OSQP()
        solver.setup(self._P, qp.f.copy(), A, qp.blower.copy(), qp.bupper.copy(), **self._settings)
        self._solver = solver

    def solve(self, qp: QPData) -> SolveOutput:
        t0 = time.perf_counter()
        try:
            if self._solver is None:
                self._setup(qp)
            else:
                self._solver.update(q=qp.f, l=qp.blower, u=qp.bupper, Ax=self._matrix_values(qp))
            res = self._solver.solve(raise_error=False)
        except Exception:  # a backend error must not escape an environment step
            self._solver = None
            return SolveOutput(self.template.f, SolveStatus.FAILED, 0, time.perf_counter() - t0)
        elapsed = time.perf_counter() - t0
        code = int(res.info.status_val)
        S = self._osqp.SolverStatus
        if code == S.OSQP_SOLVED:
            status = SolveStatus.OPTIMAL
        elif code in (S.OSQP_PRIMAL_INFEASIBLE, S.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            status = SolveStatus.INFEASIBLE
        else:
            status = SolveStatus.FAILED
        x = np.asarray(res.x) if res.x is not None else self.template.f
        return SolveOutput(x, status, int(res.info.iter), elapsed)


SOLVERS: dict[str, type[QPSolver]] = {"daqp": DaqpSolver, "osqp": OsqpSolver}


def make_solver(name: str, template: QPData, pattern: np.ndarray | None = None,
                **options) -> QPSolver:
    """Instantiate backend ``name`` for ``template``.

    Raises:
        UnknownOptionError: If ``name`` is not one of :data:`SOLVERS`.
    """
    cls = SOLVERS.get(name)
    if cls is None:
        raise UnknownOptionError("solver", name, tuple(SOLVERS))
    return cls(template, pattern, **options)
