"""Numba kernels that build coarse levels: coarse free masks and boundary coefficients.

A coarse cell is free iff all of its 8 children are free (absent children of an odd-sized grid
count as blocked), so coarse obstacles contain the fine ones. Re-discretizing the 7-point
operator on such a coarse mask with "0 at the centre of the blocked coarse neighbour" would put
the coarse Dirichlet boundary up to 1.5 fine cells away from the fine one, and the coarse
correction would then be wrong exactly where the residual of a warm update lives. Instead each
coarse free cell gets, per blocked face, the distance ``θ`` [coarse cells] from its centre to
the fine boundary along that axis (mean over the 4 child lines, recursively from the finer
level's θ; on the finest level the boundary is the centre of the blocked cell, ``θ = 1``).
Linear extrapolation to a zero at distance ``θ`` gives the ghost value ``x (1 - 1/θ)``, i.e.
the face adds ``1/θ`` to the diagonal (6 on an unobstructed cell), keeping the operator
symmetric positive definite. On a plain box this is the classical cell-centred wall correction
and it takes the V-cycle from ~0.45 to ~0.1 per cycle.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(inline="always")
def _coarse_free(m, ci, cj, ck, require_all):
    nf0 = m.shape[0] - 2
    nf1 = m.shape[1] - 2
    nf2 = m.shape[2] - 2
    nfree = 0
    for di in range(2):
        for dj in range(2):
            for dk in range(2):
                i = 2 * ci - 1 + di
                j = 2 * cj - 1 + dj
                k = 2 * ck - 1 + dk
                if i <= nf0 and j <= nf1 and k <= nf2 and m[i, j, k]:
                    nfree += 1
    return nfree == 8 if require_all else nfree > 0


@njit(parallel=True, cache=True, fastmath=False)
def coarsen_mask(m, mc, require_all):
    """Coarse mask from the 8 children (absent children of odd sizes count as blocked).

    Args:
        m: Fine padded uint8 mask.
        mc: Coarse padded uint8 mask (output, ghost ring left 0).
        require_all: True: coarse cell free iff all children are free; False: iff any is.

    Returns:
        Number of free coarse cells.
    """
    count = 0
    for ci in prange(1, mc.shape[0] - 1):
        for cj in range(1, mc.shape[1] - 1):
            for ck in range(1, mc.shape[2] - 1):
                free = _coarse_free(m, ci, cj, ck, require_all)
                mc[ci, cj, ck] = 1 if free else 0
                count += 1 if free else 0
    return count


@njit(cache=True, fastmath=False)
def coarsen_mask_box(m, mc, lo, hi):
    """:func:`coarsen_mask` (all children free) on the padded coarse cells ``[lo, hi)`` only.

    Args:
        m: Fine padded uint8 mask.
        mc: Coarse padded uint8 mask, updated on the box.
        lo, hi: (3,) int padded coarse index bounds, inside ``[1, shape - 1)``.

    Returns:
        Change of the number of free coarse cells.
    """
    delta = 0
    for ci in range(lo[0], hi[0]):
        for cj in range(lo[1], hi[1]):
            for ck in range(lo[2], hi[2]):
                free = _coarse_free(m, ci, cj, ck, True)
                delta += (1 if free else 0) - np.int64(mc[ci, cj, ck])
                mc[ci, cj, ck] = 1 if free else 0
    return delta


@njit(inline="always")
def _fine_theta(thf, base, d, i, j, k):
    return 1.0 if base else thf[d, i, j, k]


@njit(inline="always")
def _cell_coefficients(mf, thf, base, mc, thc, dc, ci, cj, ck):
    nfree = (mc[ci - 1, cj, ck] + mc[ci + 1, cj, ck] + mc[ci, cj - 1, ck]
             + mc[ci, cj + 1, ck] + mc[ci, cj, ck - 1] + mc[ci, cj, ck + 1])
    if mc[ci, cj, ck] == 0 or nfree == 6:
        dc[ci, cj, ck] = 6.0  # θ is only ever read on blocked faces
    else:
        diag = 0.0
        for a in range(3):
            for sg in range(2):
                step = 1 if sg else -1
                d = 2 * a + sg
                nb0 = ci + step if a == 0 else ci
                nb1 = cj + step if a == 1 else cj
                nb2 = ck + step if a == 2 else ck
                if mc[nb0, nb1, nb2]:
                    diag += 1.0
                    continue
                total = 0.0
                for u in range(2):
                    for v in range(2):
                        # child on the blocked side, then 1 and 2 fine cells beyond it
                        f0 = 2 * ci - 1 + _off(a, 0, sg, u, v)
                        f1 = 2 * cj - 1 + _off(a, 1, sg, u, v)
                        f2 = 2 * ck - 1 + _off(a, 2, sg, u, v)
                        e0 = step if a == 0 else 0
                        e1 = step if a == 1 else 0
                        e2 = step if a == 2 else 0
                        if not _free(mf, f0 + e0, f1 + e1, f2 + e2):
                            total += 0.5 + _fine_theta(thf, base, d, f0, f1, f2)
                        elif not _free(mf, f0 + 2 * e0, f1 + 2 * e1, f2 + 2 * e2):
                            total += 1.5 + _fine_theta(
                                thf, base, d, f0 + e0, f1 + e1, f2 + e2
                            )
                        else:
                            total += 3.5
                theta = 0.125 * total  # mean over 4 lines, / 2 for coarse units
                thc[d, ci, cj, ck] = theta
                diag += 1.0 / theta
        dc[ci, cj, ck] = diag


@njit(parallel=True, cache=True, fastmath=False)
def boundary_coefficients(mf, thf, base, mc, thc, dc):
    """Per-face boundary distances ``thc`` and diagonal ``dc`` of the coarse level.

    Args:
        mf: Fine padded uint8 mask.
        thf: (6, fine padded shape) fine θ [fine cells] (ignored when ``base``).
        base: Whether the fine level is the finest (θ = 1 everywhere).
        mc: Coarse padded uint8 mask (from :func:`coarsen_mask`).
        thc: (6, coarse padded shape) output θ [coarse cells]; face d = 2 * axis + (sign > 0).
        dc: Coarse padded float64 output diagonal (6 with no blocked neighbour).
    """
    for ci in prange(1, mc.shape[0] - 1):
        for cj in range(1, mc.shape[1] - 1):
            for ck in range(1, mc.shape[2] - 1):
                _cell_coefficients(mf, thf, base, mc, thc, dc, ci, cj, ck)


@njit(cache=True, fastmath=False)
def boundary_coefficients_box(mf, thf, base, mc, thc, dc, lo, hi):
    """:func:`boundary_coefficients` on the padded coarse cells ``[lo, hi)`` only (a patch
    after a local change of ``mf``: see ``Hierarchy.build``)."""
    for ci in range(lo[0], hi[0]):
        for cj in range(lo[1], hi[1]):
            for ck in range(lo[2], hi[2]):
                _cell_coefficients(mf, thf, base, mc, thc, dc, ci, cj, ck)


@njit(inline="always")
def _off(a, axis, sg, u, v):
    if axis == a:
        return sg
    return u if axis == (a + 1) % 3 else v


@njit(inline="always")
def _free(mf, i, j, k):
    # indices may step past the ghost ring (2 cells beyond the last one): blocked
    if i < 1 or j < 1 or k < 1:
        return False
    if i > mf.shape[0] - 2 or j > mf.shape[1] - 2 or k > mf.shape[2] - 2:
        return False
    return mf[i, j, k] != 0


@njit(inline="always", fastmath=False)
def _extrapolate_plane(x, m, th, i):
    n0, n1, n2 = x.shape
    for j in range(n1):
        for k in range(n2):
            if m[i, j, k]:
                continue
            acc = 0.0
            cnt = 0
            for a in range(3):
                for sg in range(2):
                    # neighbour C on side sg of N sees N on its opposite side
                    step = 1 if sg else -1
                    ci = i + step if a == 0 else i
                    cj = j + step if a == 1 else j
                    ck = k + step if a == 2 else k
                    if ci < 0 or cj < 0 or ck < 0 or ci >= n0 or cj >= n1 or ck >= n2:
                        continue
                    if m[ci, cj, ck] == 0:
                        continue
                    d = 2 * a + (1 - sg)
                    acc += x[ci, cj, ck] * (1.0 - 1.0 / th[d, ci, cj, ck])
                    cnt += 1
            x[i, j, k] = acc / cnt if cnt else 0.0


@njit(parallel=True, cache=True, fastmath=False)
def extrapolate_into_blocked(x, m, th):
    """Fill blocked cells (and the ghost ring) next to free cells with boundary-consistent values.

    Before a coarse correction is interpolated, each blocked coarse cell N that touches free
    cells C gets the mean over them of ``x_C (1 - 1/θ_C)`` (the linear extrapolation that is
    zero at the boundary distance θ the coarse operator uses), so the trilinear prolongation
    sees the same boundary as the coarse solve. Callers re-zero ``x`` before the level is
    relaxed again. (Only blocked cells are written and only free ones read: planes are
    independent.) The cycles use the precomputed sparse twin (:mod:`._extrap`); this dense
    scan is its reference.
    """
    for ii in prange(x.shape[0]):
        _extrapolate_plane(x, m, th, np.int64(ii))  # prange indices are unsigned: keep signed


@njit(cache=True, fastmath=False)
def extrapolate_into_blocked_ser(x, m, th):
    """Serial twin of :func:`extrapolate_into_blocked` (small levels: no parallel region)."""
    for i in range(x.shape[0]):
        _extrapolate_plane(x, m, th, i)


@njit(cache=True, fastmath=False)
def fold_blocked(rc, mc, weight):
    """Move the restricted residual of blocked coarse cells to their free face neighbours.

    Fine cells next to an obstacle often sit under a blocked coarse cell; dropping their
    residual would leave the coarse problem blind to the boundary layer. Each blocked cell's
    value is split over its free face neighbours (times ``weight``), then zeroed. The loop
    scatters from the blocked cells (a minority) instead of gathering at every free cell;
    serial, since neighbouring blocked cells scatter into the same free cell.
    """
    n0, n1, n2 = rc.shape
    for i in range(1, n0 - 1):
        for j in range(1, n1 - 1):
            for k in range(1, n2 - 1):
                if mc[i, j, k]:
                    continue
                v = rc[i, j, k]
                if v == 0.0:
                    continue
                rc[i, j, k] = 0.0
                nf = _free_neighbours(mc, i, j, k)
                if nf == 0:
                    continue
                share = weight * v / nf
                for a in range(3):
                    for sg in range(2):
                        step = 1 if sg else -1
                        ni = i + step if a == 0 else i
                        nj = j + step if a == 1 else j
                        nk = k + step if a == 2 else k
                        if mc[ni, nj, nk]:
                            rc[ni, nj, nk] += share


@njit(inline="always")
def _free_neighbours(mc, i, j, k):
    # i, j, k is an interior cell, so its 6 neighbours are inside the padded array
    return (mc[i - 1, j, k] + mc[i + 1, j, k] + mc[i, j - 1, k] + mc[i, j + 1, k]
            + mc[i, j, k - 1] + mc[i, j, k + 1])
