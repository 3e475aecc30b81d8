"""The restricted residual of a carried-over iterate, recomputed only where it changed.

A loose warm solve (:func:`.mixed.solve_loose`) ends in one pass that restricts the float64
residual of its answer into level 1 (:func:`._split_mixed.residual_store_restrict`); when no
further cycle follows, that restriction is left unfolded in ``coarse.b``. The next loose solve
may continue from the same float32 iterate (:meth:`.hierarchy.Hierarchy.take_iterate`): it
zeroes the newly blocked cells and relaxes a shell around the changed cells, so the fine
residual changes only within city-block distance ``radius`` (the relaxed region's, plus one
for the stencil) of a changed cell. :func:`restrict_changed` recomputes the coarse cells with
a child there, each with the formula and order of ``residual_store_restrict``; every other
coarse value is already that of the new residual. On the 100³ moving scene that is a few
thousand of level 1's 125 000 cells, against a full restriction pass (~0.9 ms).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from psf_gym.poisson._planes import touch_row
from psf_gym.poisson._split_mixed import pair_residuals


@njit(inline="always", fastmath=False)
def _pair_rows(x, m, bc, inv_s2, i, j, lo, hi, pair):
    # pair[q - lo] += re + ro of split row (i, j) for q in [lo, hi): the residuals that
    # residual_store_restrict sums, same formula and order, a contiguous loop.
    for q in range(lo, hi):
        re, ro, _, _ = pair_residuals(x, m, bc, inv_s2, i, j, q)
        pair[q - lo] += re + ro


@njit(cache=True, fastmath=False)
def _mark_rows(idx, count, radius, nf0, nf1, nc0, nc1, nc2, span, rows):
    # The coarse rows, with their k-spans in ``span``, of the coarse cells to recompute.
    # A fine cell within city-block distance ``radius`` of a changed cell has its coarse
    # parent (fine padded i -> (i + 1) // 2, k -> (k - 1) // 2 + 1) within (radius + 3) // 2
    # of that cell's parent: per axis the parents are at most ceil(d / 2) apart. Each coarse
    # row gets the k-span covering those balls (a superset: recomputing a value that did not
    # change rewrites it exactly).
    crad = (radius + 3) // 2
    nrows = 0
    for c in range(count):
        i0, j0, k0 = (idx[c, 0] + 1) // 2, (idx[c, 1] + 1) // 2, (idx[c, 2] - 1) // 2 + 1
        for ci in range(max(1, i0 - crad), min(nc0, i0 + crad) + 1):
            rem = crad - abs(ci - i0)
            for cj in range(max(1, j0 - rem), min(nc1, j0 + rem) + 1):
                r = rem - abs(cj - j0)
                nrows = touch_row(span, rows, nrows, ci, cj, max(1, k0 - r), min(nc2, k0 + r))
    return nrows


@njit(parallel=True, cache=True, fastmath=False)
def _recompute_rows(x, m, bc, inv_s2, rc, span, rows, nrows):
    nf0, nf1 = x.shape[1] - 2, x.shape[2] - 2
    done = np.zeros(nrows, dtype=np.int64)
    for r in prange(nrows):  # (each coarse row is written by one iteration)
        ci, cj = rows[r, 0], rows[r, 1]
        lo, hi = span[0, ci, cj] - 1, span[1, ci, cj]  # unpadded coarse q in [lo, hi)
        pair = np.zeros(hi - lo)
        # the 8-child sums in residual_store_restrict's order: rows (di, dj), then q
        for di in range(2):
            i = 2 * ci - 1 + di
            if i > nf0:
                continue
            for dj in range(2):
                j = 2 * cj - 1 + dj
                if j > nf1:
                    continue
                _pair_rows(x, m, bc, inv_s2, i, j, lo, hi, pair)
        for q in range(lo, hi):
            rc[ci, cj, q + 1] = 0.125 * pair[q - lo]
        done[r] = hi - lo
        span[0, ci, cj] = 0
        span[1, ci, cj] = 0
    return done.sum()


def restrict_changed(x, m, bc, inv_s2, idx, count, radius, rc, span, rows) -> int:
    """Recompute ``rc`` on the coarse cells with a child within ``radius`` of a changed cell.

    Args:
        x: (2, n0+2, n1+2, nh+1) split iterate (float32).
        m: Same-shape uint8 split mask of the current free set.
        bc: Constant forcing; inv_s2: 1 / spacing^2 [1/m^2].
        idx: (cap, 3) int64 padded natural fine indices of the changed cells.
        count: Number of them.
        radius: City-block radius [fine cells] of the region where the residual changed.
        rc: Coarse padded right-hand side holding the unfolded restriction of the previous
            residual; updated in place (bitwise what a full restriction of the new residual
            writes there).
        span: (2, nc0 + 2, nc1 + 2) int64 scratch, 0 on entry and on return.
        rows: (>= (nc0 + 2) * (nc1 + 2), 2) int64 scratch.

    Returns:
        Number of coarse cells recomputed.
    """
    nrows = _mark_rows(idx, count, radius, x.shape[1] - 2, x.shape[2] - 2, rc.shape[0] - 2,
                       rc.shape[1] - 2, rc.shape[2] - 2, span, rows)
    return int(_recompute_rows(x, m, bc, inv_s2, rc, span, rows, nrows)) if nrows else 0


class ChangedRestriction:
    """Scratch buffers of :func:`restrict_changed` for a coarse level of interior ``shape``."""

    def __init__(self, shape: tuple[int, int, int]) -> None:
        self.span = np.zeros((2, shape[0] + 2, shape[1] + 2), dtype=np.int64)
        self.rows = np.empty(((shape[0] + 2) * (shape[1] + 2), 2), dtype=np.int64)

    def update(self, x, m, bc: float, inv_s2: float, idx: np.ndarray, count: int, radius: int,
               rc: np.ndarray) -> int:
        """:func:`restrict_changed` with these buffers; returns the coarse cells recomputed."""
        return restrict_changed(x, m, bc, inv_s2, idx, count, radius, rc, self.span,
                                self.rows)
