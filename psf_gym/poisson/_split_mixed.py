"""Numba kernels at the two ends of a mixed-precision correction solve (:mod:`.mixed`).

Both work in the red-black split layout of :mod:`._split` and do float64 arithmetic whatever
the storage type of their inputs:

* :func:`defect_par`: the residual ``r = f - A x`` of the base iterate ``x`` (float32 or
  float64 storage) into the float32 right-hand side of the correction solve (which starts
  from ``e = 0`` by *assigning* its first prolongation), fused with its 8-child restriction
  and its squared norm;
* :func:`sum_residual_store`: ``h = x + e`` in float64, stored in the natural layout, fused
  with the float64 residual norm of that sum (the formula of ``_split.residual_store_par``):
  the answer and its stopping test in one pass, without materializing the split sum;
* :func:`add_into`: ``x + e`` in float64 into the float64 finest level, only needed when a
  further refinement round starts from that sum;
* :func:`residual_store`: ``h = x`` (a float32 iterate, the loose warm update of
  :func:`.mixed.solve_loose`) in float64, fused with the float64 residual norm of that ``h``;
  :func:`residual_store_restrict` also restricts that residual (the next cycle's right-hand
  side, should the test fail), so that a cycle of the loose update ends in one pass.

Constant forcing only (the PSF case); ghost and blocked entries of ``x`` and ``e`` hold 0.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_AT0 = np.zeros(3, dtype=np.int64)  # the offset of an uncropped answer


@njit(inline="always")
def _f64(v):
    return np.float64(v)


@njit(inline="always", fastmath=False)
def _defect_rows(x, m, bc, inv_s2, r, i, j, pair, sq, re, ro):
    # Same residual formula and order as ``_split._accumulate_rows`` (constant rhs), into the
    # row buffers ``re``/``ro`` first: stores into r/e inside the arithmetic loop (arrays that
    # LLVM cannot prove distinct from x) kept it from vectorizing.
    n = x.shape[3] - 1
    for q in range(n):
        p = q + 1
        lap_e = (_f64(x[0, i - 1, j, q]) + x[0, i + 1, j, q] + x[0, i, j - 1, q]
                 + x[0, i, j + 1, q] + x[1, i, j, q] + x[1, i, j, p]
                 - 6.0 * x[0, i, j, q]) * inv_s2
        lap_o = (_f64(x[1, i - 1, j, p]) + x[1, i + 1, j, p] + x[1, i, j - 1, p]
                 + x[1, i, j + 1, p] + x[0, i, j, q] + x[0, i, j, p]
                 - 6.0 * x[1, i, j, p]) * inv_s2
        a = m[0, i, j, q] * (bc - lap_e)
        b = m[1, i, j, p] * (bc - lap_o)
        re[q] = a
        ro[q] = b
        pair[q] += a + b
        sq[q] += a * a + b * b
    for q in range(n):
        r[0, i, j, q] = re[q]
        r[1, i, j, q + 1] = ro[q]


@njit(inline="always", fastmath=False)
def _defect_plane(x, m, bc, inv_s2, r, rc, ci):
    nf0 = x.shape[1] - 2
    nf1 = x.shape[2] - 2
    nh = x.shape[3] - 1
    pair = np.empty(nh)
    sq = np.zeros(nh)
    re = np.empty(nh)
    ro = np.empty(nh)
    for cj in range(1, rc.shape[1] - 1):
        pair[:] = 0.0
        for di in range(2):
            i = 2 * ci - 1 + di
            if i > nf0:
                continue
            for dj in range(2):
                j = 2 * cj - 1 + dj
                if j > nf1:
                    continue
                _defect_rows(x, m, bc, inv_s2, r, i, j, pair, sq, re, ro)
        for q in range(nh):
            rc[ci, cj, q + 1] = 0.125 * pair[q]
    acc = 0.0
    for q in range(nh):
        acc += sq[q]
    return acc


@njit(parallel=True, cache=True, fastmath=False)
def defect_par(x, m, bc, inv_s2, r, rc):
    """Residual of the base iterate as the right-hand side of a correction solve.

    Args:
        x: (2, n0+2, n1+2, h+1) split base iterate (float32 or float64).
        m: Same-shape uint8 split mask.
        bc: Constant forcing [unit of h / m^2].
        inv_s2: 1 / spacing^2 [1/m^2].
        r: Split float32 output: ``bc - A x`` on free cells, 0 on blocked ones.
        rc: Coarse padded float64 right-hand side (output): 8-child mean of ``r``.

    Returns:
        ``||bc - A x||_2^2`` over the free cells (float64).
    """
    acc = 0.0
    for ci in prange(1, rc.shape[0] - 1):
        acc += _defect_plane(x, m, bc, inv_s2, r, rc, ci)
    return acc


@njit(parallel=True, cache=True, fastmath=False)
def add_into(dst, x, e):
    """``dst = x + e`` in float64 over whole split arrays (ghost and blocked entries: 0 + 0).

    Args:
        dst: Split float64 output (the float64 finest level's iterate).
        x: Split base iterate (float32 or float64; may be ``dst`` itself).
        e: Split float32 correction.
    """
    for a in range(2):
        for i in prange(x.shape[1]):
            for j in range(x.shape[2]):
                for q in range(x.shape[3]):
                    dst[a, i, j, q] = _f64(x[a, i, j, q]) + _f64(e[a, i, j, q])


@njit(inline="always")
def _v(x, e, a, i, j, q):
    return _f64(x[a, i, j, q]) + _f64(e[a, i, j, q])


@njit(inline="always", fastmath=False)
def _sum_rows(x, e, m, bc, inv_s2, h, i, j, sq):
    # The per-cell arithmetic of ``_split._accumulate_rows`` (constant rhs) on v = x + e, each
    # neighbour summed in float64 exactly as ``add_into`` would have stored it.
    n2 = h.shape[2]
    for q in range(x.shape[3] - 1):
        p = q + 1
        ve = _v(x, e, 0, i, j, q)
        vo = _v(x, e, 1, i, j, p)
        lap_e = (_v(x, e, 0, i - 1, j, q) + _v(x, e, 0, i + 1, j, q) + _v(x, e, 0, i, j - 1, q)
                 + _v(x, e, 0, i, j + 1, q) + _v(x, e, 1, i, j, q) + vo
                 - 6.0 * ve) * inv_s2
        lap_o = (_v(x, e, 1, i - 1, j, p) + _v(x, e, 1, i + 1, j, p) + _v(x, e, 1, i, j - 1, p)
                 + _v(x, e, 1, i, j + 1, p) + ve + _v(x, e, 0, i, j, p)
                 - 6.0 * vo) * inv_s2
        re = m[0, i, j, q] * (bc - lap_e)
        ro = m[1, i, j, p] * (bc - lap_o)
        sq[q] += re * re + ro * ro
        h[i - 1, j - 1, 2 * q] = ve
        if 2 * q + 1 < n2:
            h[i - 1, j - 1, 2 * q + 1] = vo


@njit(parallel=True, cache=True, fastmath=False)
def sum_residual_store(x, e, m, bc, inv_s2, h):
    """``h = x + e`` (float64, natural layout) and the squared residual norm of that ``h``.

    Args:
        x: (2, n0+2, n1+2, nh+1) split base iterate (float32 or float64).
        e: Same-shape split float32 correction.
        m: Same-shape uint8 split mask.
        bc: Constant forcing [unit of h / m^2].
        inv_s2: 1 / spacing^2 [1/m^2].
        h: (n0, n1, n2) float64 output.

    Returns:
        ``||bc - A h||_2^2`` over the free cells, bitwise what ``add_into`` followed by
        ``_split.residual_store_par`` on the float64 sum returns (same formula and order).
    """
    nh = x.shape[3] - 1
    acc = 0.0
    for i in prange(1, x.shape[1] - 1):
        sq = np.zeros(nh)
        for j in range(1, x.shape[2] - 1):
            _sum_rows(x, e, m, bc, inv_s2, h, i, j, sq)
        for q in range(nh):
            acc += sq[q]
    return acc


@njit(inline="always", fastmath=False)
def pair_residuals(x, m, bc, inv_s2, i, j, q):
    """(re, ro, ve, vo): the float64 residuals of E[q] and O[q + 1] of split row (i, j) (the
    k-children of coarse cell q) and their float64 values, from the stored values of ``x``."""
    p = q + 1
    ve = _f64(x[0, i, j, q])
    vo = _f64(x[1, i, j, p])
    lap_e = (_f64(x[0, i - 1, j, q]) + _f64(x[0, i + 1, j, q]) + _f64(x[0, i, j - 1, q])
             + _f64(x[0, i, j + 1, q]) + _f64(x[1, i, j, q]) + vo
             - 6.0 * ve) * inv_s2
    lap_o = (_f64(x[1, i - 1, j, p]) + _f64(x[1, i + 1, j, p]) + _f64(x[1, i, j - 1, p])
             + _f64(x[1, i, j + 1, p]) + ve + _f64(x[0, i, j, p])
             - 6.0 * vo) * inv_s2
    return m[0, i, j, q] * (bc - lap_e), m[1, i, j, p] * (bc - lap_o), ve, vo


@njit(inline="always", fastmath=False)
def _store_rows(x, m, bc, inv_s2, h, at, n2, i, j, sq, pair=None):
    # ``_sum_rows`` with e = 0: the float64 residual of the float64 values of x (and, with
    # ``pair``, the residuals of the k-children pairs summed into it, as ``_defect_rows``).
    # Natural cell (a, b, c) of the (n0, n1, n2) problem goes to h[at + (a, b, c)].
    # The stores into h come in a second loop: inside the arithmetic loop (h is an array LLVM
    # cannot prove distinct from x) they kept it scalar, as in _defect_rows: 1.9x slower at
    # 100³ (residual_store_restrict alone, session 15).
    nh = x.shape[3] - 1
    for q in range(nh):
        re, ro, _, _ = pair_residuals(x, m, bc, inv_s2, i, j, q)
        sq[q] += re * re + ro * ro
        if pair is not None:
            pair[q] += re + ro
    row = h[at[0] + i - 1, at[1] + j - 1]
    k0 = at[2]
    half = n2 // 2
    for q in range(half):
        row[k0 + 2 * q] = _f64(x[0, i, j, q])
        row[k0 + 2 * q + 1] = _f64(x[1, i, j, q + 1])
    if n2 & 1:
        row[k0 + n2 - 1] = _f64(x[0, i, j, half])


def residual_store(x, m, bc, inv_s2, h):
    """``h = x`` (float64, natural layout) and the squared float64 residual norm of that ``h``.

    Args:
        x: (2, n0+2, n1+2, nh+1) split iterate (float32 or float64).
        m: Same-shape uint8 split mask.
        bc: Constant forcing [unit of h / m^2].
        inv_s2: 1 / spacing^2 [1/m^2].
        h: (n0, n1, n2) float64 output.

    Returns:
        ``||bc - A h||_2^2`` over the free cells: bitwise :func:`sum_residual_store` with a
        zero correction (same formula and order).
    """
    return residual_store_at(x, m, bc, inv_s2, h, _AT0, h.shape[2])


@njit(parallel=True, cache=True, fastmath=False)
def residual_store_at(x, m, bc, inv_s2, h, at, n2):
    """:func:`residual_store` into the box of ``h`` at offset ``at`` (3,) int64: natural cell
    (a, b, c) of the (n0, n1, n2) problem is stored in ``h[at + (a, b, c)]`` (``n2``: the
    problem's last axis; ``h`` C-contiguous, e.g. the full grid of a cropped solve)."""
    nh = x.shape[3] - 1
    acc = 0.0
    for i in prange(1, x.shape[1] - 1):
        sq = np.zeros(nh)
        for j in range(1, x.shape[2] - 1):
            _store_rows(x, m, bc, inv_s2, h, at, n2, i, j, sq)
        for q in range(nh):
            acc += sq[q]
    return acc


@njit(inline="always", fastmath=False)
def _store_restrict_plane(x, m, bc, inv_s2, h, at, n2, rc, ci):
    # ``_defect_plane`` writing h = x (float64) instead of the split residual.
    nf0 = x.shape[1] - 2
    nf1 = x.shape[2] - 2
    nh = x.shape[3] - 1
    pair = np.empty(nh)
    sq = np.zeros(nh)
    for cj in range(1, rc.shape[1] - 1):
        pair[:] = 0.0
        for di in range(2):
            i = 2 * ci - 1 + di
            if i > nf0:
                continue
            for dj in range(2):
                j = 2 * cj - 1 + dj
                if j > nf1:
                    continue
                _store_rows(x, m, bc, inv_s2, h, at, n2, i, j, sq, pair)
        for q in range(nh):
            rc[ci, cj, q + 1] = 0.125 * pair[q]
    acc = 0.0
    for q in range(nh):
        acc += sq[q]
    return acc


def residual_store_restrict(x, m, bc, inv_s2, h, rc):
    """:func:`residual_store` fused with the 8-child restriction of that residual into ``rc``.

    Args:
        x, m, bc, inv_s2, h: As in :func:`residual_store`.
        rc: Coarse padded right-hand side (output), as :func:`defect_par` writes it.

    Returns:
        ``||bc - A h||_2^2`` over the free cells (the squares of :func:`residual_store`,
        summed per coarse plane); ``h`` and ``rc`` bitwise what :func:`residual_store` and
        :func:`defect_par` write.
    """
    return residual_store_restrict_at(x, m, bc, inv_s2, h, _AT0, h.shape[2], rc)


@njit(parallel=True, cache=True, fastmath=False)
def residual_store_restrict_at(x, m, bc, inv_s2, h, at, n2, rc):
    """:func:`residual_store_restrict` storing into the box of ``h`` at ``at`` (as
    :func:`residual_store_at`)."""
    acc = 0.0
    for ci in prange(1, rc.shape[0] - 1):
        acc += _store_restrict_plane(x, m, bc, inv_s2, h, at, n2, rc, ci)
    return acc
