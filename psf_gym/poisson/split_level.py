"""The finest multigrid level in the red-black split layout of :mod:`._split`.

It mirrors what the cycles call on a natural-layout :class:`~.level.Level` (``sweep``,
``restrict_residual``, ``add_prolonged``, ``x``, ``load``/``store``), so :mod:`.multigrid`
runs either one as level 0; the coarse levels stay in the natural layout.
"""

from __future__ import annotations

import numba
import numpy as np

from psf_gym.poisson import _extrap as ex
from psf_gym.poisson import _split as sp
from psf_gym.poisson import _split_io as sio
from psf_gym.poisson._fold import fold_level
from psf_gym.poisson.level import FOLD_WEIGHT, PARALLEL_MIN_CELLS, Level


class SplitFine:
    """The finest level in the red-black split layout of :mod:`._split` (the cycles' hot path).

    Same interface as :class:`Level` for what the cycles call on level 0 (``sweep``,
    ``restrict_residual``, ``add_prolonged``, ``x``); the natural-layout level 0 keeps the mask
    that the coarse levels and the windowed update are built from.

    Args:
        shape: Interior shape (n0, n1, n2).
        dtype: Storage and arithmetic type of ``x`` and ``b``: float64, or float32 for the
            base iterate and the correction of the mixed-precision solver (:mod:`.mixed`).
        mask: Optional split mask to share (a twin of another level); default: a fresh one.

    Attributes:
        shape: Interior shape (n0, n1, n2).
        spacing: Cell size [m].
        m: Split uint8 free mask.
        x: Split iterate.
        b: Split right-hand side (non-constant forcing, or the defect of a correction solve).
    """

    def __init__(self, shape: tuple[int, int, int], dtype=np.float64,
                 mask: np.ndarray | None = None) -> None:
        self.shape = shape
        self.spacing = 1.0
        storage = sp.split_shape(shape)
        self.m = np.zeros(storage, dtype=np.uint8) if mask is None else mask
        self.x = np.zeros(storage, dtype=dtype)
        self.b = np.zeros(storage, dtype=dtype)
        self.parallel = int(np.prod(shape)) >= PARALLEL_MIN_CELLS
        # Scalars in the storage type, so that a float32 level computes in float32 SIMD.
        self._t = np.dtype(dtype).type
        self._c6, self._c16 = self._t(6.0), self._t(1.0 / 6.0)

    def twin(self, dtype=np.float32) -> SplitFine:
        """A level with the same (shared) mask and spacing and its own ``x``/``b`` arrays."""
        out = SplitFine(self.shape, dtype, mask=self.m)
        out.spacing = self.spacing
        return out

    @property
    def s2(self) -> float:
        return self.spacing * self.spacing

    def load_mask(self, free: np.ndarray) -> None:
        """Set the split mask to the bool ``free`` (n0, n1, n2)."""
        sio.load_mask(self.m, free)

    def sweep(self, b, bc: float, const: bool, omega: float, sweeps: int = 1) -> None:
        """``sweeps`` red-black relaxation sweeps of ``x`` in place (fused when serial)."""
        t = self._t
        args = (self.x, self.m, b, t(bc), const, t(self.s2), t(omega), self._c16)
        if self.parallel and numba.get_num_threads() > 1:
            for _ in range(sweeps):
                sp.sweep_par(*args)
        else:
            sp.sweep_ser(*args, sweeps)

    def restrict_residual(self, b, bc: float, const: bool, coarse: Level) -> float:
        """Write the restricted residual into ``coarse.b``; return the squared residual norm."""
        fn = sp.residual_restrict_par if self.parallel else sp.residual_restrict_ser
        t = self._t
        r2 = fn(self.x, self.m, b, t(bc), const, t(1.0 / self.s2), self._c6, coarse.b)
        fold_level(coarse, FOLD_WEIGHT)
        return r2

    def restrict_constant(self, bc: float, coarse: Level) -> None:
        """``coarse.b`` = the restriction of the constant rhs ``bc`` (= the restricted residual
        of ``x = 0``, whatever ``x`` holds)."""
        sp.restrict_constant(self.m, bc, coarse.b)
        fold_level(coarse, FOLD_WEIGHT)

    def residual_norm2(self, b, bc: float, const: bool) -> float:
        """Squared 2-norm of the residual over the free cells."""
        t = self._t
        return sp.residual_norm2(self.x, self.m, b, t(bc), const, t(1.0 / self.s2), self._c6)

    def add_prolonged(self, coarse: Level, assign: bool = False) -> None:
        """``x += P coarse.x`` on the free cells (see :meth:`Level.add_prolonged`);
        ``assign``: ``x = P coarse.x`` (then ``x`` need not be zeroed first)."""
        ex.apply_level(coarse)
        fn = sp.prolong_add_par if self.parallel else sp.prolong_add_ser
        fn(self.x, self.m, coarse.x, assign)

    def residual_store(self, bc: float, h: np.ndarray) -> float:
        """Squared residual norm (constant rhs ``bc``) fused with :meth:`store` into ``h``."""
        t = self._t
        return sp.residual_store_par(self.x, self.m, t(bc), t(1.0 / self.s2), self._c6, h)

    def correct_smooth_restrict(self, coarse: Level, b, bc: float, const: bool, omega: float,
                                sweeps: int, assign: bool = False) -> float:
        """``add_prolonged(coarse, assign)``, ``sweep(..., sweeps)``, ``restrict_residual(...)``.

        (One wavefront pass for all three was measured 20% slower than three passes: its
        ~8-plane working set no longer fits in L2.)

        Returns:
            Squared residual norm of the updated iterate.
        """
        self.add_prolonged(coarse, assign)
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
