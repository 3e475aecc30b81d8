"""Local bounds on |∇h| and on the Hessian of a spline PSF over boxes, from a block cache.

The sampled-data margin of the filter needs M_h (a Lipschitz constant of ∇h) and L_h (a
bound on |∇h|) only on the points a sample can reach in one hold period, i.e. the box of
half-width ρ_i around it. The global bounds of :class:`~psf_gym.field.SafetyFunction` are
maxima over the whole grid and are dominated by the steepest cells (the buffered obstacles'
rims), often ten times the local values where a sample actually is.

The field is the tensor-product quadratic B-spline with the cell samples as coefficients.
At a point with rounded continuous index m (per axis), ∂_a h is a convex combination of
first differences along a of the cells m−1..m+1, ∂_aa h of second differences centred on
those cells and ∂_ab h of mixed differences of them (nonnegative weights summing to one,
as derived in ``SafetyFunction.hessian_bound``). Over a box, m ranges over
``floor(u ± ρ/s + 0.5)``, so the maxima of those differences over the cell range widened by
one cell per side bound the derivatives everywhere in it; cells outside the grid count as 0,
exactly as the field treats them.

Scanning every cell of every box costs ~20 µs per sample. Instead the nine difference maxima
are cached per block of ``BLOCK``³ cells, filled lazily the first time a box touches the
block (a static scene fills a few hundred blocks once; a moving one refills what the robot
touches after each solve), and a box's bound is the maximum over the blocks covering it:
never below the exact box bound, at most ``BLOCK − 1`` cells wider per side.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: Block edge [cells] of the cache.
BLOCK = 4
#: Cells outside the grid a box may reach: beyond two cells every coefficient is 0.
_PAD = 4
#: Boxes covering more blocks than this use the global bounds (they are no tighter).
MAX_BLOCKS = 1000


@nb.njit(cache=True, fastmath=False)
def _cell(h, i, j, k):
    nx, ny, nz = h.shape
    if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
        return h[i, j, k]
    return 0.0


@nb.njit(inline="always", fastmath=False)
def _axis_terms(out, c, px, py, pz, mxm, mym, mzm):
    # First differences (both sides) and second differences of one cell along x, y, z.
    out[0] = max(out[0], abs(px - c), abs(c - mxm))
    out[1] = max(out[1], abs(py - c), abs(c - mym))
    out[2] = max(out[2], abs(pz - c), abs(c - mzm))
    out[3] = max(out[3], abs(px - 2.0 * c + mxm))
    out[4] = max(out[4], abs(py - 2.0 * c + mym))
    out[5] = max(out[5], abs(pz - 2.0 * c + mzm))


@nb.njit(inline="always", fastmath=False)
def _mixed(h, i, j, k, c, si, sj, out):
    # The mixed differences xy, xz, yz of corner (si, sj) of cell (i, j, k), inside the grid.
    a = h[i + si, j + sj, k] - h[i + si, j, k] - h[i, j + sj, k] + c
    b = h[i + si, j, k + sj] - h[i + si, j, k] - h[i, j, k + sj] + c
    e = h[i, j + si, k + sj] - h[i, j + si, k] - h[i, j, k + sj] + c
    out[6] = max(out[6], abs(a))
    out[7] = max(out[7], abs(b))
    out[8] = max(out[8], abs(e))


@nb.njit(cache=True, fastmath=False)
def _scan(h, lo, hi, out):
    """Max |differences| (9,) over cells lo..hi (inclusive, (3,)), written into ``out``.

    Components: first differences x, y, z (both sides); second differences x, y, z; mixed
    differences xy, xz, yz of the four 2×2 blocks that have the cell as a corner.
    """
    out[:] = 0.0
    nx, ny, nz = h.shape
    for i in range(lo[0], hi[0] + 1):
        for j in range(lo[1], hi[1] + 1):
            for k in range(lo[2], hi[2] + 1):
                inner = 1 <= i < nx - 1 and 1 <= j < ny - 1 and 1 <= k < nz - 1
                if inner:
                    c = h[i, j, k]
                    px, py, pz = h[i + 1, j, k], h[i, j + 1, k], h[i, j, k + 1]
                    mxm, mym, mzm = h[i - 1, j, k], h[i, j - 1, k], h[i, j, k - 1]
                else:
                    c = _cell(h, i, j, k)
                    px, py, pz = _cell(h, i + 1, j, k), _cell(h, i, j + 1, k), _cell(h, i, j, k + 1)
                    mxm, mym = _cell(h, i - 1, j, k), _cell(h, i, j - 1, k)
                    mzm = _cell(h, i, j, k - 1)
                _axis_terms(out, c, px, py, pz, mxm, mym, mzm)
                for si in (-1, 1):
                    for sj in (-1, 1):
                        if inner:
                            _mixed(h, i, j, k, c, si, sj, out)
                            continue
                        a = (_cell(h, i + si, j + sj, k) - _cell(h, i + si, j, k)
                             - _cell(h, i, j + sj, k) + c)
                        b = (_cell(h, i + si, j, k + sj) - _cell(h, i + si, j, k)
                             - _cell(h, i, j, k + sj) + c)
                        e = (_cell(h, i, j + si, k + sj) - _cell(h, i, j + si, k)
                             - _cell(h, i, j, k + sj) + c)
                        out[6] = max(out[6], abs(a))
                        out[7] = max(out[7], abs(b))
                        out[8] = max(out[8], abs(e))


@nb.njit(cache=True, fastmath=False)
def _scan_inner(h, i0, j0, k0, out):
    """:func:`_scan` of the ``BLOCK``³ cells from (i0, j0, k0) when they and their face and
    edge neighbours lie inside the grid: no bounds checks and no branch per cell (2.3x
    faster: the 234 blocks of a moving-scene step, 0.50 against 0.22 ms), every term with
    ``_scan``'s expression, so the maxima are bitwise ``_scan``'s (a maximum does not depend
    on the order it is taken in)."""
    for d in range(9):
        out[d] = 0.0
    for i in range(i0, i0 + BLOCK):
        for j in range(j0, j0 + BLOCK):
            for k in range(k0, k0 + BLOCK):
                c = h[i, j, k]
                px, py, pz = h[i + 1, j, k], h[i, j + 1, k], h[i, j, k + 1]
                mxm, mym, mzm = h[i - 1, j, k], h[i, j - 1, k], h[i, j, k - 1]
                _axis_terms(out, c, px, py, pz, mxm, mym, mzm)
                _mixed(h, i, j, k, c, -1, -1, out)
                _mixed(h, i, j, k, c, -1, 1, out)
                _mixed(h, i, j, k, c, 1, -1, out)
                _mixed(h, i, j, k, c, 1, 1, out)


@nb.njit(cache=True, fastmath=False)
def _fill_block(h, blocks, bi, bj, bk):
    """Scan block (bi, bj, bk) into ``blocks`` once (only the first box touching it)."""
    lo, hi, acc = np.empty(3, np.int64), np.empty(3, np.int64), np.empty(9)
    lo[0], lo[1], lo[2] = bi * BLOCK - _PAD, bj * BLOCK - _PAD, bk * BLOCK - _PAD
    for a in range(3):
        hi[a] = lo[a] + BLOCK - 1
    if (lo[0] >= 1 and lo[1] >= 1 and lo[2] >= 1 and hi[0] + 1 < h.shape[0]
            and hi[1] + 1 < h.shape[1] and hi[2] + 1 < h.shape[2]):
        _scan_inner(h, lo[0], lo[1], lo[2], acc)
    else:
        _scan(h, lo, hi, acc)
    blocks[bi, bj, bk, :] = acc  # maxima of |differences|: >= 0, which marks it filled


@nb.njit(cache=True, fastmath=False)
def _box_bounds(h, blocks, lower, inv, points, radius, grad_out, hess_out, wide):
    """Per-box (|∇h| bound, Hessian bound); ``wide[n]`` set where the box has too many blocks."""
    nx, ny, nz = h.shape
    for n in range(points.shape[0]):
        r = radius[n] * inv
        # block range per axis, written out: this loop runs once per sample and call
        u = (points[n, 0] - lower[0]) * inv - 0.5
        i0 = (math.floor(min(max(u - r, -3.0), nx + 2.0) + 0.5) - 1 + _PAD) // BLOCK
        i1 = (math.floor(min(max(u + r, -3.0), nx + 2.0) + 0.5) + 1 + _PAD) // BLOCK
        u = (points[n, 1] - lower[1]) * inv - 0.5
        j0 = (math.floor(min(max(u - r, -3.0), ny + 2.0) + 0.5) - 1 + _PAD) // BLOCK
        j1 = (math.floor(min(max(u + r, -3.0), ny + 2.0) + 0.5) + 1 + _PAD) // BLOCK
        u = (points[n, 2] - lower[2]) * inv - 0.5
        k0 = (math.floor(min(max(u - r, -3.0), nz + 2.0) + 0.5) - 1 + _PAD) // BLOCK
        k1 = (math.floor(min(max(u + r, -3.0), nz + 2.0) + 0.5) + 1 + _PAD) // BLOCK
        wide[n] = (i1 - i0 + 1) * (j1 - j0 + 1) * (k1 - k0 + 1) > MAX_BLOCKS
        if wide[n]:
            continue
        d0 = d1 = d2 = d3 = d4 = d5 = d6 = d7 = d8 = 0.0
        for bi in range(i0, i1 + 1):
            for bj in range(j0, j1 + 1):
                for bk in range(k0, k1 + 1):
                    if blocks[bi, bj, bk, 0] < 0.0:  # not filled yet
                        _fill_block(h, blocks, bi, bj, bk)
                    d0 = max(d0, blocks[bi, bj, bk, 0])
                    d1 = max(d1, blocks[bi, bj, bk, 1])
                    d2 = max(d2, blocks[bi, bj, bk, 2])
                    d3 = max(d3, blocks[bi, bj, bk, 3])
                    d4 = max(d4, blocks[bi, bj, bk, 4])
                    d5 = max(d5, blocks[bi, bj, bk, 5])
                    d6 = max(d6, blocks[bi, bj, bk, 6])
                    d7 = max(d7, blocks[bi, bj, bk, 7])
                    d8 = max(d8, blocks[bi, bj, bk, 8])
        grad_out[n] = math.sqrt(d0 ** 2 + d1 ** 2 + d2 ** 2) * inv
        hess_out[n] = math.sqrt(d3 ** 2 + d4 ** 2 + d5 ** 2
                                + 2.0 * (d6 ** 2 + d7 ** 2 + d8 ** 2)) * inv * inv


class BlockBounds:
    """Lazily filled block cache of difference maxima of one coefficient array.

    Args:
        h: Spline coefficients (nx, ny, nz); must not change while the cache lives (the
            field makes a new cache with every solve).
        lower: (3,) grid lower corner [m].
        spacing: Voxel size [m].
    """

    def __init__(self, h: np.ndarray, lower: np.ndarray, spacing: float) -> None:
        self._h = np.ascontiguousarray(h, dtype=np.float64)
        self._lower = np.ascontiguousarray(lower, dtype=np.float64)
        self._inv = 1.0 / float(spacing)
        nb_ = tuple(-(-(n + 2 * _PAD) // BLOCK) for n in self._h.shape)
        # -1 marks a block not computed yet (filled ones hold maxima of |differences| >= 0),
        # so a box query reads one array
        self._blocks = np.full((*nb_, 9), -1.0)

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(h, blocks, lower, 1/spacing): the arguments of :func:`_box_bounds` for
        compiled callers that fuse the box query (they fill the cache in place)."""
        return self._h, self._blocks, self._lower, self._inv

    @property
    def filled_blocks(self) -> int:
        """Number of blocks computed so far."""
        return int(np.count_nonzero(self._blocks[..., 0] >= 0.0))

    def box_bounds(self, points: np.ndarray, radius: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bounds over the boxes of half-width ``radius`` (N,) [m] around ``points`` (N, 3).

        Returns:
            (gradient_bound (N,) [h/m], hessian_bound (N,) [h/m²], wide (N,) bool); where
            ``wide`` is True the box covers more than :data:`MAX_BLOCKS` blocks and its two
            entries are undefined: use the global bounds there.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        rad = np.ascontiguousarray(radius, dtype=np.float64)
        n = pts.shape[0]
        grad, hess, wide = np.empty(n), np.empty(n), np.empty(n, dtype=np.bool_)
        _box_bounds(self._h, self._blocks, self._lower, self._inv, pts, rad,
                    grad, hess, wide)
        return grad, hess, wide
