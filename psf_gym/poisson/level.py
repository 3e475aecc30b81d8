"""One level of the multigrid hierarchy: its padded work arrays and the kernels the cycles call.

:class:`Level` holds a level's mask, iterate, right-hand side and (coarse levels) the
re-discretized diagonal with its boundary distances; :func:`set_lists` gives a coarse level its
extrapolation and fold lists. :class:`~psf_gym.poisson.hierarchy.Hierarchy` owns the levels
of one shape; :class:`~psf_gym.poisson.split_level.SplitFine` is the finest level's
split-layout twin with the same interface.
"""

from __future__ import annotations

import numpy as np

from psf_gym.poisson import _extrap as ex
from psf_gym.poisson import _stencil as st
from psf_gym.poisson import _warm as wk
from psf_gym.poisson._fold import build as build_fold
from psf_gym.poisson._fold import fold_level
from psf_gym.poisson._planes import Deferred

PARALLEL_MIN_CELLS = 32 * 32 * 32
"""Levels with at least this many cells use the parallel kernels."""

FOLD_WEIGHT = 1.0
COARSE_DTYPE = np.float32
"""Storage and arithmetic type of the coarse levels. They only carry corrections, whose ~1e-7
float32 rounding is far below the 0.1 a cycle needs; the finest level's residual (the
stopping test) is float64 either way. float32 doubles the SIMD lanes of their kernels, which
are compute-bound (level 1 cost ~40% of a cycle in float64)."""
DENSE_FIRST = 1
"""Applications of a parallel coarse level's extrapolation and fold that run the dense kernels
after each build or patch, before the lists are built (:class:`._planes.Deferred`; 0: build
the lists with the level, the baseline)."""
DENSE_FIRST_SERIAL = 2
"""The same for the serial (small) levels, which a loose update's W-cycle visits twice."""


class Level:
    """Padded work arrays of one level.

    Attributes:
        shape: Interior shape (n0, n1, n2).
        spacing: Cell size [m].
        m: (n0+2, n1+2, n2+2) uint8 free mask, ghost ring 0.
        x: Same-shape float64 iterate (solution on level 0, correction below).
        b: Same-shape float64 right-hand side (unused on level 0 when forcing is constant).
        d: Same-shape float64 diagonal coefficients (coarse levels only; 6 on level 0).
        dinv: ``1 / d`` (coarse levels only), what the smoother multiplies by.
        th: (6, padded shape) boundary distances [cells] of blocked faces (coarse levels only).
        ext: Boundary extrapolation lists of a coarse level (:mod:`._extrap`).
        fold: Residual fold lists of a coarse level (:mod:`._fold`).
        nfree: Number of free cells after the last :meth:`Hierarchy.build`.
        parallel: Whether this level uses the parallel kernels.
    """

    def __init__(self, shape: tuple[int, int, int], spacing: float, coarse: bool = False) -> None:
        padded = tuple(n + 2 for n in shape)
        dt = COARSE_DTYPE if coarse else np.float64
        self.shape = shape
        self.spacing = spacing
        self.m = np.zeros(padded, dtype=np.uint8)
        self.x = np.zeros(padded, dtype=dt)
        self.b = np.zeros(padded, dtype=dt)
        self.coarse = coarse
        self._t = np.dtype(dt).type
        self.d = np.full(padded, 6.0, dtype=dt) if coarse else st.dummy_rhs()
        self.dinv = np.full(padded, 1.0 / 6.0, dtype=dt) if coarse else st.dummy_rhs()
        self.th = np.ones((6, *padded)) if coarse else st.dummy_rhs()[None]
        self.nfree = 0
        self.parallel = int(np.prod(shape)) >= PARALLEL_MIN_CELLS
        # coarse levels, set by Hierarchy.build (Deferred, Extrapolation or KeptExtrapolation)
        self.ext = None
        self.fold = None  # coarse levels: residual fold lists (._fold), set with ``ext``
        self.mark: np.ndarray | None = None  # coarse levels: ._patch scratch, on first use

    @property
    def s2(self) -> float:
        return self.spacing * self.spacing

    def sweep(self, b, bc: float, const: bool, omega: float, sweeps: int = 1) -> None:
        """``sweeps`` red-black relaxation sweeps of ``x`` in place."""
        t = self._t
        args = (self.x, self.m, b, t(bc), const, self.dinv, not self.coarse, t(self.s2),
                t(omega))
        if not self.parallel:
            # one call for all sweeps: on small levels the dispatch costs more than a sweep
            st.rb_sweeps_ser(*args, sweeps)
            return
        for _ in range(sweeps):
            st.rb_sweep_par(*args)

    def restrict_residual(self, b, bc: float, const: bool, coarse: Level) -> float:
        """Write the restricted residual into ``coarse.b``; return the squared residual norm."""
        fn = st.residual_restrict_par if self.parallel else st.residual_restrict_ser
        t = self._t
        r2 = fn(self.x, self.m, b, t(bc), const, self.d, not self.coarse, t(1.0 / self.s2),
                coarse.b, coarse.m)
        fold_level(coarse, FOLD_WEIGHT)
        return r2

    def add_prolonged(self, coarse: Level) -> None:
        """``x += P coarse.x`` on the free cells (``coarse.x`` is extrapolated into its
        blocked cells first, so it must be re-zeroed before ``coarse`` is relaxed again)."""
        ex.apply_level(coarse)
        fn = st.prolong_add_par if self.parallel else st.prolong_add_ser
        fn(self.x, self.m, coarse.x)

    # The finest-level interface shared with SplitFine (the natural layout is the baseline).
    dummy = st.dummy_rhs()

    def correct_smooth_restrict(self, coarse: Level, b, bc: float, const: bool, omega: float,
                                sweeps: int, assign: bool = False) -> float:
        """``add_prolonged(coarse)`` (``assign``: onto ``x = 0``), ``sweep(..., sweeps)``,
        ``restrict_residual(...)``."""
        if assign:
            self.x.fill(0.0)
        self.add_prolonged(coarse)
        self.sweep(b, bc, const, omega, sweeps)
        return self.restrict_residual(b, bc, const, coarse)

    def residual_norm2(self, b, bc: float, const: bool) -> float:
        """Squared 2-norm of the residual over the free cells."""
        return st.residual_norm2(self.x, self.m, b, bc, const, self.d, not self.coarse,
                                 1.0 / self.s2)

    def load(self, dst: np.ndarray, src: np.ndarray, lo: float = -np.inf) -> int:
        """``dst`` (padded) = ``max(src, lo)`` on free cells, 0 elsewhere; returns #non-finite."""
        return int(wk.load_clamped(dst, src, self.m, lo))

    def store(self, h: np.ndarray) -> None:
        """Copy the interior of ``x`` into ``h``."""
        st.store_interior(h, self.x)

    def relax_around(self, b, bc: float, const: bool, idx: np.ndarray, count: int) -> None:
        """Gauss-Seidel on the 3x3x3 blocks around ``idx[:count]`` (padded indices)."""
        wk.relax_around(self.x, self.m, b, bc, const, self.s2, idx, count)


def set_lists(parent: Level, coarse: Level, ext: bool = True) -> None:
    """Give ``coarse`` the extrapolation (unless not ``ext``) and fold lists of its current
    masks: :class:`._planes.Deferred`, with :data:`DENSE_FIRST` (parallel levels) or
    :data:`DENSE_FIRST_SERIAL` (small ones) dense applications first; built now when that
    count is 0."""
    dense = DENSE_FIRST if coarse.parallel else DENSE_FIRST_SERIAL
    if dense > 0:
        if ext:
            coarse.ext = Deferred(dense)
        coarse.fold = Deferred(dense, parent.m)
    else:
        if ext:
            coarse.ext = ex.build(coarse.m, coarse.th)
        coarse.fold = build_fold(parent.m, coarse.m)
