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
listed row by row (:func:`shell_lists`: k-intervals marked in a reusable array), or, for
many changed cells, breadth first (:func:`dilate` and :func:`flat_cells`); the passes cost
``PASSES`` x the shell's free cells, so a large change (many obstacles moved, where the
shell grows to a good part of the grid and a cycle is saved less often) skips them: above
:data:`MAX_WORK` cell updates per grid cell the solver keeps the plain 3x3x3 Gauss-Seidel
pass of ``relax_around``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from psf_gym.poisson._planes import touch_row
from psf_gym.poisson._split_io import _pos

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
PARALLEL_MIN_FREE = 65536
"""Shells with at least this many free cells relax on all threads (:func:`sor_passes`)."""
LOOSE_RADIUS = 6
LOOSE_PASSES = 4
"""Shell of the loose warm update (:func:`.mixed.solve_loose`, ``tol`` >= 1e-3: the moving-scene
wrapper's 3e-3 in one cycle). Replaying 80 recorded steps of the moving scene at 100³ (two
seeds, each step warm-started from the previous one's answer), the largest residual after
one cycle: radius 8 with 6 passes 1.20e-3, radius 6 with 4 passes 1.73e-3, radius 5 with 4
passes 2.39e-3, radius 4 with 4 passes 3.79e-3 (29 steps above 3e-3); per solve, same
process, 2 threads, 228 solves each: 16.6 ms (radius 8) against 15.3 ms (radius 6, 4 passes)."""


@njit(cache=True, fastmath=False)
def dilate(idx, count, mark, radius, out):
    """Cells within city-block distance ``radius`` of ``idx[:count]``, breadth first (with
    :func:`flat_cells`, the lists of :func:`shell_lists` for a large change).

    Args:
        idx: (cap, 3) int64 padded natural indices of the changed cells.
        count: Number of them.
        mark: Padded uint8 array, 0 on entry; the listed cells are left marked 1 (clear them
            with :func:`unmark`).
        radius: Dilation [cells].
        out: (cap_out, 3) int64 output.

    Returns:
        Number of cells listed, or -1 when they do not fit in ``out`` (the marks of those
        listed are still set).
    """
    n0, n1, n2 = mark.shape[0] - 2, mark.shape[1] - 2, mark.shape[2] - 2
    cap = out.shape[0]
    n = 0
    for c in range(count):
        i, j, k = idx[c, 0], idx[c, 1], idx[c, 2]
        if mark[i, j, k] == 0:
            if n == cap:
                return -1
            mark[i, j, k] = 1
            out[n, 0], out[n, 1], out[n, 2] = i, j, k
            n += 1
    start = 0
    for _ in range(radius):
        end = n
        for c in range(start, end):
            i, j, k = out[c, 0], out[c, 1], out[c, 2]
            for d in range(6):
                a, b, e = i, j, k
                if d == 0:
                    a -= 1
                elif d == 1:
                    a += 1
                elif d == 2:
                    b -= 1
                elif d == 3:
                    b += 1
                elif d == 4:
                    e -= 1
                else:
                    e += 1
                if a < 1 or a > n0 or b < 1 or b > n1 or e < 1 or e > n2 or mark[a, b, e]:
                    continue
                if n == cap:
                    return -1
                mark[a, b, e] = 1
                out[n, 0], out[n, 1], out[n, 2] = a, b, e
                n += 1
        start = end
    return n


@njit(cache=True, fastmath=False)
def unmark(mark, cells, n):
    """Reset the marks of ``cells[:n]`` to 0."""
    for c in range(n):
        mark[cells[c, 0], cells[c, 1], cells[c, 2]] = 0


@njit(cache=True, fastmath=False)
def flat_cells(cells, n, m, lin, kn):
    """Flat split-layout indices of the free cells of ``cells[:n]``, red (even i + j + k)
    first.

    Args:
        cells: (cap, 3) padded natural indices.
        n: Number of cells.
        m: Split uint8 mask (see ``_split``).
        lin: (cap,) int64 output: each free cell's index into ``x.ravel()``.
        kn: (cap, 2) int64 output: the indices of its two k neighbours (the other half).

    Returns:
        (number of red cells, number of free cells).
    """
    count = 0
    for color in range(2):
        if color == 1:
            red = count
        for c in range(n):
            i, j, kp = cells[c, 0], cells[c, 1], cells[c, 2]
            if (i + j + kp) & 1 != color:
                continue
            count = _list_cell(m, i, j, kp, lin, kn, count)
    return red, count


@njit(inline="always")
def _list_cell(m, i, j, kp, lin, kn, listed):
    # Append padded natural cell (i, j, kp) to the lists if it is free: its flat split index
    # and those of its two k neighbours (the other half). Returns the new list length.
    par, q = _pos(kp)
    if not m[par, i, j, q]:
        return listed
    d1, d2, d3 = m.shape[1], m.shape[2], m.shape[3]
    pl, ql = _pos(kp - 1)
    pr, qr = _pos(kp + 1)
    lin[listed] = ((par * d1 + i) * d2 + j) * d3 + q
    kn[listed, 0] = ((pl * d1 + i) * d2 + j) * d3 + ql
    kn[listed, 1] = ((pr * d1 + i) * d2 + j) * d3 + qr
    return listed + 1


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


@njit(cache=True, fastmath=False)
def shell_lists(idx, count, radius, n0, n1, n2, m, mark, span, rows, lin, kn, cap):
    """The free cells within city-block distance ``radius`` of ``idx[:count]``, as the
    split-layout lists of :func:`flat_cells` (red first), built row by row.

    Each changed cell marks, in every row (i, j) within ``radius`` of it, the k-interval that
    its city-block ball covers there; the rows are then scanned over the span they were
    marked in. Same cells as :func:`dilate` (the ball clipped to the grid box: city-block
    paths stay in the box) followed by :func:`flat_cells`, without the breadth-first queue
    (100³ moving scene, ~200 changed cells, radius 6: 0.88 ms for those two).

    Args:
        idx: (cap, 3) int64 padded natural indices of the changed cells.
        count: Number of them.
        radius: Dilation [cells].
        n0, n1, n2: Interior grid shape.
        m: Split uint8 mask (see ``_split``).
        mark: Padded natural uint8 array, 0 on entry and on return.
        span: (2, n0 + 2, n1 + 2) int64, 0 on entry and on return: each row's marked k-span.
        rows: (>= (n0 + 2) * (n1 + 2), 2) int64 scratch: the touched rows.
        lin, kn: Outputs as in :func:`flat_cells` (at least ``cap`` entries).
        cap: Most shell cells (free or not) to accept.

    Returns:
        (number of red cells, number of free cells), or (-1, -1) when the shell has more than
        ``cap`` cells (nothing listed).
    """
    nrows = 0
    total = 0
    for c in range(count):
        i0, j0, k0 = idx[c, 0], idx[c, 1], idx[c, 2]
        for i in range(max(1, i0 - radius), min(n0, i0 + radius) + 1):
            rem = radius - abs(i - i0)
            for j in range(max(1, j0 - rem), min(n1, j0 + rem) + 1):
                r = rem - abs(j - j0)
                lo, hi = max(1, k0 - r), min(n2, k0 + r)
                nrows = touch_row(span, rows, nrows, i, j, lo, hi)
                row = mark[i, j]
                for k in range(lo, hi + 1):
                    total += 1 - row[k]  # (cells newly marked)
                    row[k] = 1
        if total > cap:
            break  # too large: stop marking (a large change would mark most of the grid)
    listed = 0
    red = 0
    if total <= cap:
        for color in range(2):
            if color == 1:
                red = listed
            for r in range(nrows):
                i, j = rows[r, 0], rows[r, 1]
                row = mark[i, j]
                # this colour's cells of the row: padded k of parity color + i + j
                k1 = span[0, i, j]
                k1 += (color + i + j + k1) & 1
                for kp in range(k1, span[1, i, j] + 1, 2):
                    if row[kp]:
                        listed = _list_cell(m, i, j, kp, lin, kn, listed)
    for r in range(nrows):
        i, j = rows[r, 0], rows[r, 1]
        row = mark[i, j]
        for k in range(span[0, i, j], span[1, i, j] + 1):
            row[k] = 0
        span[0, i, j] = 0
        span[1, i, j] = 0
    if total > cap:
        return -1, -1
    return red, listed


def _cells_cap(size: int, passes: int) -> int:
    # Most shell cells the passes may relax: MAX_WORK cell updates per grid cell.
    return max(64, int(MAX_WORK * size / passes) + 1)


class Shell:
    """Reusable buffers of the shell relaxation for one grid shape."""

    def __init__(self, shape: tuple[int, int, int]):
        self.shape = tuple(int(n) for n in shape)
        self.mark = np.zeros(tuple(n + 2 for n in shape), dtype=np.uint8)
        self.span = np.zeros((2, shape[0] + 2, shape[1] + 2), dtype=np.int64)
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
            red, free = shell_lists(idx, count, radius, *self.shape, m, self.mark, self.span,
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
