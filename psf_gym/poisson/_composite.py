"""Numba kernels of the composite warm update (:mod:`psf_gym.poisson.composite`).

The iterate is never materialized on the whole fine grid during the cycles: it is
``h0 + P E`` (the warm start plus the prolongation of the accumulated level-1 correction ``E``)
everywhere, except inside a few window boxes where fine smoothing made it ``h0 + P E + w``
(stored in small padded window arrays). :func:`assemble_residual` forms that field once, into
the returned array, fused with its exact float64 residual.

Index conventions are those of :mod:`._stencil`: fine and coarse arrays are padded by one ghost
cell, the fine padded index ``I`` has the coarse parent ``(I + 1) // 2`` and the far parent
``parent - 1`` (odd ``I``) or ``parent + 1`` (even ``I``), weights 3/4 and 1/4 per axis.
A window box ``[lo, hi)`` (unpadded fine cells) is stored with a one-cell halo: local padded
index ``a`` is unpadded cell ``lo - 1 + a``, i.e. global padded index ``lo + a``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from psf_gym._mask_diff import differing_planes


@njit(inline="always")
def _parents(i):
    c = (i + 1) // 2
    return c, (c - 1 if (i & 1) else c + 1)


@njit(inline="always", fastmath=False)
def _prolong_at(ec, i, j, k):
    # The arithmetic of ``_stencil._prolong_plane`` at one fine padded cell (i, j, k).
    ci, ni = _parents(i)
    cj, nj = _parents(j)
    ck, nk = _parents(k)
    near = 0.75 * (0.75 * ec[ci, cj, ck] + 0.25 * ec[ci, nj, ck]) + 0.25 * (
        0.75 * ec[ni, cj, ck] + 0.25 * ec[ni, nj, ck])
    far = 0.75 * (0.75 * ec[ci, cj, nk] + 0.25 * ec[ci, nj, nk]) + 0.25 * (
        0.75 * ec[ni, cj, nk] + 0.25 * ec[ni, nj, nk])
    return 0.75 * near + 0.25 * far


@njit(parallel=True, cache=True, fastmath=False)
def prolong_window(xw, m, ec, lo0, lo1, lo2):
    """``xw += P ec`` on every globally free cell of a window array, halo included.

    Args:
        xw: (w0+2, w1+2, w2+2) float64 window array (box + one-cell halo).
        m: Global padded uint8 fine mask.
        ec: Coarse padded correction (extrapolated into its blocked cells).
        lo0, lo1, lo2: Unpadded lower corner of the box.
    """
    for a in prange(xw.shape[0]):
        for b in range(xw.shape[1]):
            for c in range(xw.shape[2]):
                i, j, k = lo0 + a, lo1 + b, lo2 + c
                if m[i, j, k]:
                    xw[a, b, c] += _prolong_at(ec, i, j, k)


@njit(cache=True, fastmath=False)
def load_window(xw, mw, src, m, lo0, lo1, lo2, lo):
    """Fill a window array from the warm start and its local mask from the global one.

    ``xw`` = ``max(src, lo)`` on globally free cells (halo included), 0 elsewhere; ``mw`` =
    the global mask on the box and 0 on the halo (the halo is Dirichlet data of the window
    sweeps).

    Returns:
        Number of non-finite entries of ``src`` read (stored as 0).
    """
    n0, n1, n2 = src.shape
    bad = 0
    for a in range(xw.shape[0]):
        for b in range(xw.shape[1]):
            for c in range(xw.shape[2]):
                g0, g1, g2 = lo0 - 1 + a, lo1 - 1 + b, lo2 - 1 + c
                inside = (0 <= g0 < n0) and (0 <= g1 < n1) and (0 <= g2 < n2)
                v = 0.0
                if inside and m[g0 + 1, g1 + 1, g2 + 1]:
                    v = src[g0, g1, g2]
                    if not np.isfinite(v):
                        bad += 1
                        v = 0.0
                    v = v if v > lo else lo
                xw[a, b, c] = v
                halo = (a == 0 or b == 0 or c == 0 or a == xw.shape[0] - 1
                        or b == xw.shape[1] - 1 or c == xw.shape[2] - 1)
                mw[a, b, c] = 0 if (halo or not inside) else m[g0 + 1, g1 + 1, g2 + 1]
    return bad


@njit(cache=True, fastmath=False)
def accumulate(acc, x):
    """``acc += x`` elementwise (acc float64, x any float type, same shape)."""
    a = acc.reshape(-1)
    b = x.reshape(-1)
    for t in range(a.shape[0]):
        a[t] += b[t]


@njit(inline="always", fastmath=False)
def _value_row(src, m, ec, wbuf, wbox, woff, lo, i, j, row, prow, crow, nbad, count):
    # Values of unpadded row (i, j) of the assembled iterate into row[1:n2 + 1]:
    # max(max(src, lo) + P ec, lo) on free cells, the window arrays' values inside the boxes.
    # Branch-free contiguous loops (the prolongation's k blend into ``prow`` first) so that
    # they vectorize. Non-finite src entries are counted anywhere (as ``_warm.load_clamped``),
    # when ``count``; their values do not matter, the caller raises.
    n2 = src.shape[2]
    p, q = i + 1, j + 1
    ci, ni = _parents(p)
    cj, nj = _parents(q)
    for c in range(ec.shape[2]):
        crow[c] = 0.75 * (0.75 * ec[ci, cj, c] + 0.25 * ec[ci, nj, c]) + 0.25 * (
            0.75 * ec[ni, cj, c] + 0.25 * ec[ni, nj, c])
    for c in range((n2 + 1) // 2):  # k = 2c: padded 2c + 1, parents c + 1 and c
        prow[2 * c] = 0.75 * crow[c + 1] + 0.25 * crow[c]
    for c in range(n2 // 2):  # k = 2c + 1: padded 2c + 2, parents c + 1 and c + 2
        prow[2 * c + 1] = 0.75 * crow[c + 1] + 0.25 * crow[c + 2]
    if count:
        bad = 0
        for k in range(n2):
            v = src[i, j, k]
            bad += 0 if v - v == 0.0 else 1  # v - v is NaN exactly for NaN and inf
        nbad[0] += bad
    for k in range(n2):
        v = src[i, j, k]
        v = (v if v > lo else lo) + prow[k]
        row[k + 1] = m[p, q, k + 1] * (v if v > lo else lo)
    for bx in range(wbox.shape[0]):
        if wbox[bx, 0] <= i < wbox[bx, 3] and wbox[bx, 1] <= j < wbox[bx, 4]:
            w1 = wbox[bx, 4] - wbox[bx, 1] + 2
            w2 = wbox[bx, 5] - wbox[bx, 2] + 2
            base = woff[bx] + ((i - wbox[bx, 0] + 1) * w1 + (j - wbox[bx, 1] + 1)) * w2
            for k in range(wbox[bx, 2], wbox[bx, 5]):
                v = wbuf[base + k - wbox[bx, 2] + 1]
                row[k + 1] = m[p, q, k + 1] * (v if v > lo else lo)


@njit(inline="always", fastmath=False)
def _value_plane(src, m, ec, wbuf, wbox, woff, lo, i, plane, prow, crow, nbad, count):
    for j in range(src.shape[1]):
        _value_row(src, m, ec, wbuf, wbox, woff, lo, i, j, plane[j + 1], prow, crow, nbad,
                   count)


@njit(parallel=True, cache=True, fastmath=False)
def assemble_residual(src, m, ec, wbuf, wbox, woff, bc, inv_s2, lo, h, nchunks):
    """Assemble the iterate into ``h`` and return its squared residual norm, in one pass.

    ``h`` (n0, n1, n2) = ``max(max(src, lo) + P ec, lo)`` on free cells outside the boxes,
    ``max(window value, lo)`` inside them, 0 on blocked cells (also inside boxes); the
    residual ``bc - A h`` is then computed from those very values (held in a 3-plane ring per
    chunk of planes; each chunk recomputes its two neighbour planes), so the returned norm is
    exactly that of ``h``.

    Args:
        src: (n0, n1, n2) warm start.
        m: Global padded uint8 fine mask.
        ec: Coarse padded accumulated correction (extrapolated into blocked cells).
        wbuf: Flat float64 storage of the window arrays (box + halo, C order).
        wbox: (nb, 6) int64 boxes ``lo0, lo1, lo2, hi0, hi1, hi2`` (unpadded, half-open).
        woff: (nb,) int64 offsets of the boxes' arrays in ``wbuf``.
        bc: Constant forcing [unit of h / m^2].
        inv_s2: 1 / spacing^2 [1/m^2].
        lo: Lower clamp (0 for f < 0, else -inf).
        h: (n0, n1, n2) float64 output.
        nchunks: Number of plane chunks (>= 1).

    Returns:
        (squared residual norm over the free cells, number of non-finite entries of src
        anywhere; when > 0 the values are unspecified and the caller raises).
    """
    n0, n1, n2 = src.shape
    sq = np.zeros(nchunks)
    bads = np.zeros(nchunks, np.int64)
    for c in prange(nchunks):
        c0 = (c * n0) // nchunks
        c1 = ((c + 1) * n0) // nchunks
        ring = np.zeros((3, n1 + 2, n2 + 2))
        prow = np.empty(n2)
        crow = np.empty(ec.shape[2])
        nbad = np.zeros(1, np.int64)
        acc = np.zeros(n2)
        for pl in range(c0 - 1, c1 + 1):
            cur = ring[(pl + 3) % 3]
            if 0 <= pl < n0:
                own = c0 <= pl < c1  # neighbour planes of other chunks: values only
                _value_plane(src, m, ec, wbuf, wbox, woff, lo, pl, cur, prow, crow, nbad, own)
                if own:
                    for j in range(n1):
                        for k in range(n2):
                            h[pl, j, k] = cur[j + 1, k + 1]
            else:
                cur[:, :] = 0.0
            i = pl - 1  # residual of the previous plane: its two neighbours are in the ring
            if c0 <= i < c1:
                prv = ring[(i + 2) % 3]
                mid = ring[(i + 3) % 3]
                for j in range(1, n1 + 1):
                    for k in range(1, n2 + 1):
                        lap = (prv[j, k] + cur[j, k] + mid[j - 1, k] + mid[j + 1, k]
                               + mid[j, k - 1] + mid[j, k + 1] - 6.0 * mid[j, k]) * inv_s2
                        r = m[i + 1, j, k] * (bc - lap)
                        acc[k - 1] += r * r
        for k in range(n2):
            sq[c] += acc[k]
        bads[c] = nbad[0]
    total = 0.0
    for c in range(nchunks):
        total += sq[c]
    return total, bads.sum()


def diff_mask_par(new: np.ndarray, old: np.ndarray, idx: np.ndarray) -> int:
    """Cells where the bool masks ``new`` and ``old`` differ, as ``_warm.diff_mask`` lists them
    (same order), with the planes scanned in parallel.

    A step of a moving scene changes a few hundred cells in a few dozen planes, so whole
    planes are compared first (:func:`psf_gym._mask_diff.differing_planes`); only a plane that
    differs gets per-row counts, and only a row that differs is gathered.

    Args:
        new, old: (n0, n1, n2) C-contiguous bool masks.
        idx: (cap, 3) int64 output of unpadded indices.

    Returns:
        Number of differing cells; when it exceeds ``cap`` nothing is stored.
    """
    return int(_gather_changed(new, old, differing_planes(new, old), idx))


@njit(parallel=True, cache=True, fastmath=False)
def _gather_changed(new, old, differ, idx):
    # The differing cells of the planes flagged in ``differ``, in C order (see diff_mask_par).
    n0, n1, n2 = new.shape
    a8, b8 = new.view(np.uint8), old.view(np.uint8)
    rows = np.zeros((n0, n1), np.int64)
    planes = np.zeros(n0, np.int64)
    for i in prange(n0):
        if not differ[i]:
            continue
        s = 0
        for j in range(n1):
            c = 0
            for k in range(n2):
                c += a8[i, j, k] ^ b8[i, j, k]  # (bools are 0 or 1)
            rows[i, j] = c
            s += c
        planes[i] = s
    offs = np.zeros(n0 + 1, np.int64)
    for i in range(n0):
        offs[i + 1] = offs[i] + planes[i]
    total = offs[n0]
    if total > idx.shape[0]:
        return total
    for i in prange(n0):
        if planes[i] == 0:
            continue
        c = offs[i]
        for j in range(n1):
            if rows[i, j] == 0:
                continue
            for k in range(n2):
                if new[i, j, k] != old[i, j, k]:
                    idx[c, 0] = i
                    idx[c, 1] = j
                    idx[c, 2] = k
                    c += 1
    return total
