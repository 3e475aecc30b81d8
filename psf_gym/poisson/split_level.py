"""The finest multigrid level in the red-black split layout of :mod:`._split`.

It mirrors what the cycles call on a natural-layout :class:`~.hierarchy.Level` (``sweep``,
``restrict_residual``, ``add_prolonged``, ``x``, ``load``/``store``), so :mod:`.multigrid`
runs either one as level 0; the coarse levels stay in the natural layout.
"""

from __future__ import annotations

import numba
import numpy as np

from psf_gym.poisson import _coarsen as co
from psf_gym.poisson import _split as sp
from psf_gym.poisson import _split_io as sio
from psf_gym.poisson.hierarchy import FOLD_WEIGHT, PARALLEL_MIN_CELLS, Level


class SplitFine:
    """The finest level in the red-black split layout of :mod:`._split` (the cycles' hot path).

    Same interface as :class:`Level` for what the cycles call on level 0 (``sweep``,
    ``restrict_residual``, ``add_prolonged``, ``x``); the natural-layout level 0 keeps the mask
    that the coarse levels and the windowed update are built from.

    Attributes:
        shape: Interior shape (n0, n1, n2).
        spacing: Cell size [m].
        m: Split uint8 free mask.
        x: Split float64 iterate.
        b: Split float64 right-hand side (used for non-constant forcing).
    """

    def __init__(self, shape: tuple[int, int, int]) -> None:
        self.shape = shape
        self.spacing = 1.0
        storage = sp.split_shape(shape)
        self.m = np.zeros(storage, dtype=np.uint8)
        self.x = np.zeros(storage)
        self.b = np.zeros(storage)
        self.parallel = int(np.prod(shape)) >= PARALLEL_MIN_CELLS

    @property
    def s2(self) -> float:
        return self.spacing * self.spacing

    def load_mask(self, free: np.ndarray) -> None:
        """Set the split mask to the bool ``free`` (n0, n1, n2)."""
        sio.load_mask(self.m, free)

    def sweep(self, b, bc: float, const: bool, omega: float, sweeps: int = 1) -> None:
        """``sweeps`` red-black relaxation sweeps of ``x`` in place (fused when serial)."""
        if self.parallel and numba.get_num_threads() > 1:
            for _ in range(sweeps):
                sp.sweep_par(self.x, self.m, b, bc, const, self.s2, omega)
        else:
            sp.sweep_ser(self.x, self.m, b, bc, const, self.s2, omega, sweeps)

    def restrict_residual(self, b, bc: float, const: bool, coarse: Level) -> float:
        """Write the restricted residual into ``coarse.b``; return the squared residual norm."""
        fn = sp.residual_restrict_par if self.parallel else sp.residual_restrict_ser
        r2 = fn(self.x, self.m, b, bc, const, 1.0 / self.s2, coarse.b)
        co.fold_blocked(coarse.b, coarse.m, FOLD_WEIGHT)
        return r2

    def residual_norm2(self, b, bc: float, const: bool) -> float:
        """Squared 2-norm of the residual over the free cells."""
        return sp.residual_norm2(self.x, self.m, b, bc, const, 1.0 / self.s2)

    def add_prolonged(self, coarse: Level) -> None:
        """``x += P coarse.x`` on the free cells (see :meth:`Level.add_prolonged`)."""
        co.extrapolate(coarse.x, coarse.m, coarse.th, coarse.parallel)
        fn = sp.prolong_add_par if self.parallel else sp.prolong_add_ser
        fn(self.x, self.m, coarse.x)

    def correct_smooth_restrict(self, coarse: Level, b, bc: float, const: bool, omega: float,
                                sweeps: int) -> float:
        """``add_prolonged(coarse)``, ``sweep(..., sweeps)``, ``restrict_residual(...)``.

        (One wavefront pass for all three was measured 20% slower than three passes: its
        ~8-plane working set no longer fits in L2.)

        Returns:
            Squared residual norm of the updated iterate.
        """
        self.add_prolonged(coarse)
        self.sweep(b, bc, const, omega, sweeps)
        return self.restrict_residual(b, bc, const, coarse)

    def load(self, dst: np.ndarray, src: np.ndarray, lo: float = -np.inf) -> int:
        """``dst`` (split) = ``max(src, lo)`` on free cells, 0 elsewhere; returns #non-finite."""
        return int(sio.load(dst, src, self.m, lo))

    def store(self, h: np.ndarray) -> None:
        """Copy the iterate into ``h`` (n0, n1, n2), natural layout."""
        sio.store(h, self.x)

    dummy = np.zeros((1, 1, 1, 1))

    def relax_around(self, b, bc: float, const: bool, idx: np.ndarray, count: int) -> None:
        """Gauss-Seidel on the 3x3x3 blocks around ``idx[:count]`` (natural padded indices)."""
        sio.relax_around(self.x, self.m, b, bc, const, self.s2, idx, count)
