"""Moving data in and out of the red-black split layout of :mod:`._split`, and the local
Gauss-Seidel pass of a warm start in that layout (:func:`relax_around`, on the cells that
:func:`load_counting` and :func:`gather_changed` find, or that :func:`resume_changed` carries
over when the warm start is the solver's own previous iterate)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from psf_gym.poisson._planes import plane_offsets


@njit(inline="always", fastmath=False)
def _load_cell(v, free, lo, clamp):
    # (value to store, 1 if v is not finite): non-finite -> 0, then the clamp, then the mask.
    # Selects, no branches: the row loops below vectorize.
    fin = (v - v) == 0.0  # False for NaN and +-inf
    w = v if fin else 0.0
    if clamp:
        w = w if w > lo else lo
    return (w if free else 0.0), (0 if fin else 1)


@njit(inline="always", fastmath=False)
def _load_row(dst, src, m, lo, clamp, i, j):
    """Split row (i + 1, j + 1) of ``dst`` from natural row (i, j) of ``src``.

    Returns:
        (non-finite entries, changed cells by the rule of :func:`load_counting`).
    """
    n2 = src.shape[2]
    half = n2 // 2
    bad = 0
    c = 0
    for q in range(half):
        ve = src[i, j, 2 * q]
        vo = src[i, j, 2 * q + 1]
        fe = m[0, i + 1, j + 1, q] != 0
        fo = m[1, i + 1, j + 1, q + 1] != 0
        we, be = _load_cell(ve, fe, lo, clamp)
        wo, bo = _load_cell(vo, fo, lo, clamp)
        dst[0, i + 1, j + 1, q] = we
        dst[1, i + 1, j + 1, q + 1] = wo
        bad += be + bo
        c += (1 if fe == (ve <= 0.0) else 0) + (1 if fo == (vo <= 0.0) else 0)
    if n2 & 1:  # the last even cell; its odd partner would lie beyond the grid
        ve = src[i, j, n2 - 1]
        fe = m[0, i + 1, j + 1, half] != 0
        we, be = _load_cell(ve, fe, lo, clamp)
        dst[0, i + 1, j + 1, half] = we
        dst[1, i + 1, j + 1, half + 1] = 0.0
        bad += be
        c += 1 if fe == (ve <= 0.0) else 0
    return bad, c


@njit(parallel=True, cache=True, fastmath=False)
def load(dst, src, m, lo):
    """``dst = max(src, lo)`` on free cells, 0 elsewhere (``src`` (n0, n1, n2), any layout).

    Returns:
        Number of non-finite entries of ``src`` anywhere (as ``_warm.load_clamped``: an
        ``initial`` with NaN is rejected even where it would be ignored); stored as 0.
    """
    bad = 0
    clamp = lo > -np.inf
    for i in prange(src.shape[0]):
        for j in range(src.shape[1]):
            bad += _load_row(dst, src, m, lo, clamp, i, j)[0]
    return bad


@njit(parallel=True, cache=True, fastmath=False)
def load_counting(dst, src, m, counts):
    """:func:`load` (no clamp) that also counts, per plane, the cells whose state changed.

    A free cell with ``src <= 0`` was blocked before, a blocked one with ``src > 0`` was free
    (the rule of ``_warm.find_changed``): the warm start's change detection rides on the pass
    that reads ``src`` anyway instead of a second, serial one.

    Args:
        dst: Split output iterate.
        src: (n0, n1, n2) warm start.
        m: Split uint8 mask of the new free set.
        counts: (n0,) int64 output: changed cells per plane.

    Returns:
        Number of non-finite entries of ``src`` (stored as 0).
    """
    bad = 0
    for i in prange(src.shape[0]):
        c = 0
        for j in range(src.shape[1]):
            b, cj = _load_row(dst, src, m, 0.0, False, i, j)
            bad += b
            c += cj
        counts[i] = c
    return bad


@njit(parallel=True, cache=True, fastmath=False)
def gather_changed(src, m, counts, idx):
    """The changed cells counted by :func:`load_counting`, as ``_warm.find_changed`` lists
    them (padded natural indices, same order); only planes with changes are read.

    Args:
        src: (n0, n1, n2) warm start.
        m: Split uint8 mask.
        counts: (n0,) per-plane counts; their sum must fit in ``idx``.
        idx: (cap, 3) int64 output.
    """
    offs = plane_offsets(counts)
    for i in prange(src.shape[0]):
        if counts[i] == 0:
            continue
        c = offs[i]
        for j in range(src.shape[1]):
            for k in range(src.shape[2]):
                par = k & 1
                free = m[par, i + 1, j + 1, (k >> 1) + par] != 0
                if free == (src[i, j, k] <= 0.0):
                    idx[c, 0] = i + 1
                    idx[c, 1] = j + 1
                    idx[c, 2] = k + 1
                    c += 1


@njit(parallel=True, cache=True, fastmath=False)
def store(dst, x):
    """``dst (n0, n1, n2) = x`` back in the natural layout."""
    n2 = dst.shape[2]
    half = n2 // 2
    for i in prange(dst.shape[0]):
        for j in range(dst.shape[1]):
            for q in range(half):  # pairs, then the odd tail: no branch in the loop
                dst[i, j, 2 * q] = x[0, i + 1, j + 1, q]
                dst[i, j, 2 * q + 1] = x[1, i + 1, j + 1, q + 1]
            if n2 & 1:
                dst[i, j, n2 - 1] = x[0, i + 1, j + 1, half]


@njit(parallel=True, cache=True, fastmath=False)
def load_mask(dst, free):
    """Split uint8 mask (1 free / 0) of the bool ``free`` (n0, n1, n2); returns #free.

    (Part of every rebuild after an obstacle move, ~1/3 of the hierarchy build when serial.)
    """
    n2 = free.shape[2]
    nh = dst.shape[3] - 1
    count = 0
    for i in prange(free.shape[0]):
        for j in range(free.shape[1]):
            for q in range(nh):
                for par in range(2):
                    k = 2 * q + par
                    f = k < n2 and free[i, j, k]
                    dst[par, i + 1, j + 1, q + par] = 1 if f else 0
                    count += 1 if f else 0
    return count


@njit(cache=True, fastmath=False)
def patch_mask(dst, free, idx, count):
    """:func:`load_mask` on the ``count`` cells ``idx`` (unpadded natural indices) only."""
    for c in range(count):
        i, j, k = idx[c, 0], idx[c, 1], idx[c, 2]
        par = k & 1
        dst[par, i + 1, j + 1, (k >> 1) + par] = 1 if free[i, j, k] else 0


@njit(inline="always")
def _pos(kp):
    # padded natural k -> (half, index): k = kp - 1 = 2q -> (0, q); k = 2p - 1 -> (1, p)
    k = kp - 1
    par = k & 1
    return par, (k + par) >> 1


@njit(cache=True, fastmath=False)
def resume_changed(x, m, idx, count, out):
    """Carry a split iterate ``x`` of the previous mask over to the new mask ``m``.

    Zeroes the changed cells that are now blocked (those now free were blocked, so they hold
    0 already): bitwise the :func:`load_counting` of the iterate's own float64 image.

    Args:
        x: Split iterate, free cells of the previous mask only.
        m: Split uint8 mask of the new free set.
        idx: (cap, 3) int64 unpadded natural indices of the changed cells (``diff_mask``).
        count: Number of them.
        out: (>= count, 3) int64: the padded indices, the list :func:`gather_changed` makes.
    """
    for c in range(count):
        i, j, k = idx[c, 0] + 1, idx[c, 1] + 1, idx[c, 2] + 1
        out[c, 0], out[c, 1], out[c, 2] = i, j, k
        par, q = _pos(k)
        if m[par, i, j, q] == 0:
            x[par, i, j, q] = 0.0


@njit(cache=True, fastmath=False)
def relax_around(x, m, b, bc, const, s2, idx, count):
    """One Gauss-Seidel pass over the free cells of the 3x3x3 block around each changed cell.

    The split twin of ``_warm.relax_around``; ``idx`` (cap, 3) holds natural padded indices.
    """
    n0 = x.shape[1] - 2
    n1 = x.shape[2] - 2
    n2 = 2 * (x.shape[3] - 1)  # upper bound; ghosts have m = 0
    for c in range(count):
        i0, j0, k0 = idx[c, 0], idx[c, 1], idx[c, 2]
        for i in range(max(1, i0 - 1), min(n0, i0 + 1) + 1):
            for j in range(max(1, j0 - 1), min(n1, j0 + 1) + 1):
                for kp in range(max(1, k0 - 1), min(n2, k0 + 1) + 1):
                    par, q = _pos(kp)
                    if not m[par, i, j, q]:
                        continue
                    pl, ql = _pos(kp - 1)
                    pr, qr = _pos(kp + 1)
                    rhs = bc if const else b[par, i, j, q]
                    x[par, i, j, q] = (
                        x[par, i - 1, j, q] + x[par, i + 1, j, q] + x[par, i, j - 1, q]
                        + x[par, i, j + 1, q] + x[pl, i, j, ql] + x[pr, i, j, qr] - s2 * rhs
                    ) / 6.0
