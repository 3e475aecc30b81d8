"""Over-relaxation of a warm start in a shell around the cells whose state changed.

After obstacles move, the warm start's residual is a sharp layer on the changed cells. The
first multigrid cycle removes it poorly: restricting a sharp layer to the coarse grids gives
a poor correction, so that cycle reduces the residual by only ~0.09 against ~0.045 for the
later ones. :data:`PASSES` red-black SOR passes (ω = :data:`OMEGA`) over the free cells within
:data:`RADIUS` cells (city-block) of a changed cell spread and flatten that layer first. In
the moving-obstacle scene at 100³ (a few hundred changed cells per step) one cycle then
reaches the wrapper's 3e-3 in every step, where two were needed. On the Poisson benchmark
scene with one obstacle moved 1 cm (389 changed cells) the residual after one cycle drops from
1.16e-2 to 1.8e-3 and after two from 5.5e-4 to 6.1e-5 (below 1e-4: two cycles instead of
three); with all ten moved (5056 cells) the shell is too large and nothing changes.

The shell (the city-block ball around the changed cells, through blocked cells too) is
listed by :mod:`._shell_lists`: row by row, or, for many changed cells, breadth first; the
passes cost
``PASSES`` x the shell's free cells, so a large change (many obstacles moved, where the
shell grows to a good part of the grid and a cycle is saved less often) skips them: above
:data:`MAX_WORK` cell updates per grid cell the solver keeps the plain 3x3x3 Gauss-Seidel
pass of ``relax_around``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from psf_gym.poisson._shell_lists import dilate, flat_cells, row_words, shell_lists, unmark

RADIUS = 8
"""Shell half-width around the changed cells [cells, city-block]. On the Poisson benchmark
scene (one obstacle moved 1 cm, 389 changed cells) the residual after two cycles: radius 6 with
10 passes at ω 1.4 (session 6) 1.73e-4, radius 8 with 10 passes 9.3e-5, with 6 passes at ω 1.3
6.1e-5, radius 10 with 8 passes at ω 1.3 5.0e-5; so at 1e-4 the warm update takes two cycles
instead of three. Replaying 76 recorded steps of the moving scene at 100³ (two seeds): at 1e-4
every step in 2 cycles (radius 6: 45 of them in 3), 1.22x faster per solve in the same
process; at 3e-3 every step in one cycle either way."""
PASSES = 6
"""Red-black SOR passes over the shell. More passes over-relax towards the shell's own frame
(a truncated problem): at radius 8, 6 passes leave less after two cycles than 8 or 10."""
OMEGA = 1.3
"""Over-relaxation factor of the passes (radius 8, 10 passes: ω 1.3 7.4e-5, 1.4 9.3e-5, 1.5
1.1e-4 after two cycles; radius 10, 6 passes, ω 1.0 1.3e-4)."""
MAX_WORK = 0.5
"""Largest ``passes x shell cells`` per grid cell for which the passes run."""
ROW_LISTS_WORK = 4
"""The shell is listed row by row (:func:`shell_lists`) while the changed cells' balls hold at
most this many times the cell cap together, else breadth first (:func:`dilate`)."""
PARALLEL_MIN_FREE = 4096
"""Shells with at least this many free cells relax on all threads (:func:`sor_passes`). The
loose update's shells in the 100³ moving scene hold 3,500-17,000 free cells (median 13,500);
there, 2 threads took 0.26 ms per relaxation against 0.48 ms on one (medians over ~600 steps,
same process, session 13; the former threshold, 65,536, kept them serial). On a synthetic
list of scattered cells, 2 threads cost as much as one from 2,000 cells up to 20,000."""
LOOSE_RADIUS = 6
LOOSE_PASSES = 4
"""Shell of the loose warm update (:func:`.mixed.solve_loose`, ``tol`` >= 1e-3: the moving-scene
wrapper's 3e-3 in one cycle). Replaying 80 recorded steps of the moving scene at 100³ (two
seeds, each step warm-started from the previous one's answer), the largest residual after
one cycle: radius 8 with 6 passes 1.20e-3, radius 6 with 4 passes 1.73e-3, radius 5 with 4
passes 2.39e-3, radius 4 with 4 passes 3.79e-3 (29 steps above 3e-3); per solve, same
process, 2 threads, 228 solves each: 16.6 ms (radius 8) against 15.3 ms (radius 6, 4 passes)."""


@njit(inline="always")
def _passes(x, lin, kn, red, count, si, sj, srhs, omega, passes, parallel):
    for _ in range(passes):
        for lo, hi in ((0, red), (red, count)):
            if parallel:
                for c in prange(lo, hi):
                    _relax_cell(x, lin, kn, c, si, sj, srhs, omega)
            else:
                for c in range(lo, hi):
                    _relax_cell(x, lin, kn, c, si, sj, srhs, omega)


@njit(inline="always")
def _relax_cell(x, lin, kn, c, si, sj, srhs, omega):
    p = lin[c]
    g = (x[p - si] + x[p + si] + x[p - sj] + x[p + sj] + x[kn[c, 0]] + x[kn[c, 1]]
         - srhs) / 6.0
    v = x[p]
    x[p] = v + omega * (g - v)


@njit(parallel=True, cache=True, fastmath=False)
def sor_passes(x, lin, kn, red, count, si, sj, srhs, omega, passes):
    """``passes`` red-black SOR passes over the cells listed by :func:`shell_lists`.

    Args:
        x: Split iterate, raveled (C order).
        lin, kn, red, count: Output of :func:`shell_lists`.
        si, sj: Flat strides of the i and j axes.
        srhs: ``spacing^2 · f`` (constant right-hand side).
        omega: Over-relaxation factor.
        passes: Number of passes (red cells, then black, each).

    Cells outside the list are fixed data. All six neighbours of a cell have the other colour,
    so the cells of one colour update independently (in parallel, bitwise the serial order).
    """
    _passes(x, lin, kn, red, count, si, sj, srhs, omega, passes, True)


@njit(cache=True, fastmath=False)
def sor_passes_ser(x, lin, kn, red, count, si, sj, srhs, omega, passes):
    """:func:`sor_passes` on one thread (bitwise the same): below :data:`PARALLEL_MIN_FREE`
    listed cells the two parallel regions per pass cost more than they save (100³ moving
    scene, 15.6k cells, 4 passes: 0.48 ms serial against 0.83 ms on 2 threads)."""
    _passes(x, lin, kn, red, count, si, sj, srhs, omega, passes, False)


def _cells_cap(size: int, passes: int) -> int:
    # Most shell cells the passes may relax: MAX_WORK cell updates per grid cell.
    return max(64, int(MAX_WORK * size / passes) + 1)


class Shell:
    """Reusable buffers of the shell relaxation for one grid shape."""

    def __init__(self, shape: tuple[int, int, int]):
        self.shape = tuple(int(n) for n in shape)
        self.mark = np.zeros(tuple(n + 2 for n in shape), dtype=np.uint8)
        self.bits = np.zeros((shape[0] + 2, shape[1] + 2, row_words(shape[2])), dtype=np.uint64)
        self.rows = np.empty(((shape[0] + 2) * (shape[1] + 2), 2), dtype=np.int64)
        self._size = int(np.prod(shape))
        cap = _cells_cap(self._size, min(PASSES, LOOSE_PASSES))
        self.lin = np.empty(cap, dtype=np.int64)
        self.kn = np.empty((cap, 2), dtype=np.int64)
        self._cells: np.ndarray | None = None  # the breadth-first list, made on first use

    @staticmethod
    def radius(loose: bool = False) -> int:
        """City-block radius [cells] of the shell :meth:`relax` relaxes."""
        return LOOSE_RADIUS if loose else RADIUS

    def relax(self, x: np.ndarray, m: np.ndarray, bc: float, s2: float, idx: np.ndarray,
              count: int, loose: bool = False) -> bool:
        """Relax the shell around ``idx[:count]`` in the split iterate ``x``.

        Args:
            loose: Use the loose update's shell (:data:`LOOSE_RADIUS`, :data:`LOOSE_PASSES`)
                instead of :data:`RADIUS`, :data:`PASSES`.

        Returns:
            False when the shell is too large for :data:`MAX_WORK` (nothing changed).
        """
        radius, passes = self.radius(loose), LOOSE_PASSES if loose else PASSES
        cap = min(_cells_cap(self._size, passes), len(self.lin))  # (PASSES set after init)
        ball = (4 * radius**3 + 6 * radius**2 + 8 * radius + 3) // 3  # city-block ball
        if count * ball <= ROW_LISTS_WORK * cap:
            red, free = shell_lists(idx, count, radius, *self.shape, m, self.bits,
                                    self.rows, self.lin, self.kn, cap)
        else:
            # Many overlapping balls: the row marks would redo most cells many times before
            # the cap stops them; the breadth-first search visits each cell once and stops at
            # the cap (100³ benchmark, all ten obstacles moved: 5056 changed cells).
            if self._cells is None:
                self._cells = np.empty((len(self.lin), 3), dtype=np.int64)
            n = int(dilate(idx, count, self.mark, radius, self._cells[:cap]))
            unmark(self.mark, self._cells, n if n >= 0 else cap)
            red, free = flat_cells(self._cells, n, m, self.lin, self.kn) if n >= 0 else (-1, 0)
        if red < 0:
            return False
        si, sj = x.shape[2] * x.shape[3], x.shape[3]
        run = sor_passes if free >= PARALLEL_MIN_FREE else sor_passes_ser
        run(x.reshape(-1), self.lin, self.kn, red, free, si, sj, s2 * bc, OMEGA, passes)
        return True
