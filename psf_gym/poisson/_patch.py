"""Patching the coarse levels of a hierarchy after a local change of the fine mask.

A full rebuild (:meth:`.hierarchy.Hierarchy._coarsen`) recomputes every coarse mask, boundary
distance ``θ`` and diagonal; after obstacles move by a cell only those near the changed fine
cells differ. Dependencies per level (unpadded indices, one axis; the kernels are those of
:mod:`._coarsen`):

* the coarse mask of ``c`` reads its children ``2c, 2c + 1`` only;
* the coefficients of ``c`` read the fine mask on ``[2c - 2, 2c + 3]`` (children and two cells
  beyond), the fine ``θ`` on ``[2c - 1, 2c + 2]`` and the coarse mask of ``c ± 1``.

So a fine cell ``f`` whose mask or ``θ`` changed can change the coarse mask of ``f // 2`` only
and the coefficients of ``c`` in ``[ceil((f - 3) / 2), floor((f + 2) / 2)]`` per axis (at most
27 cells, which contain ``f // 2`` dilated by one: the coarse mask neighbours). The patch
walks down the levels with cell lists: the changed fine cells give the coarse cells whose
mask is recomputed and those whose coefficients are; the cells whose coarse mask or ``θ``
changed are the changed cells of the next level (the diagonal is not read there). All masks
of a level are recomputed before its coefficients, since coefficients read neighbouring
masks. The result is bitwise the arrays of
a full rebuild on every entry the cycles read (``θ`` of faces that are no longer blocked keeps
a stale value in both cases; it is never read): a test compares them. The extrapolation and
residual fold lists (:mod:`._fold`) are rebuilt per level, as after a rebuild.

The work is proportional to the changed cells, not to a box around them: in the 100³ moving
scene ~200 fine cells change per step, spread over a box of 11% of the grid (one articulated
obstacle), and level 1 then recomputes ~3,000 of its 125,000 cells.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from psf_gym.poisson import _coarsen as co
from psf_gym.poisson import _extrap as ex
from psf_gym.poisson.level import set_lists


@njit(cache=True, fastmath=False)
def _targets(src, nsrc, n0, n1, n2, mark, masks, coefs):
    """The coarse cells (unpadded, level shape ``(n0, n1, n2)``) whose mask (``masks``) and
    coefficients (``coefs``) the changed finer cells ``src[:nsrc]`` (unpadded) can change;
    returns their counts. ``mark``: padded uint8 scratch of the coarse level, 0 on entry and
    on return (bit 1: listed for the mask, bit 2: for the coefficients)."""
    nm = nc = 0
    for s in range(nsrc):
        f0, f1, f2 = src[s, 0], src[s, 1], src[s, 2]
        p0, p1, p2 = f0 // 2, f1 // 2, f2 // 2
        if (mark[p0 + 1, p1 + 1, p2 + 1] & 1) == 0:
            mark[p0 + 1, p1 + 1, p2 + 1] |= 1
            masks[nm, 0], masks[nm, 1], masks[nm, 2] = p0, p1, p2
            nm += 1
        for c0 in range(max((f0 - 2) // 2, 0), min((f0 + 2) // 2, n0 - 1) + 1):
            for c1 in range(max((f1 - 2) // 2, 0), min((f1 + 2) // 2, n1 - 1) + 1):
                for c2 in range(max((f2 - 2) // 2, 0), min((f2 + 2) // 2, n2 - 1) + 1):
                    if (mark[c0 + 1, c1 + 1, c2 + 1] & 2) == 0:
                        mark[c0 + 1, c1 + 1, c2 + 1] |= 2
                        coefs[nc, 0], coefs[nc, 1], coefs[nc, 2] = c0, c1, c2
                        nc += 1
    for s in range(nm):
        mark[masks[s, 0] + 1, masks[s, 1] + 1, masks[s, 2] + 1] = 0
    for s in range(nc):
        mark[coefs[s, 0] + 1, coefs[s, 1] + 1, coefs[s, 2] + 1] = 0
    return nm, nc


@njit(cache=True, fastmath=False)
def _masks(mf, mc, cells, n, changed):
    """Recompute the coarse mask (all children free) of ``cells[:n]`` (unpadded); list those
    whose mask changed in ``changed``. Returns (change of the free count, number changed)."""
    delta = 0
    nch = 0
    for s in range(n):
        ci, cj, ck = cells[s, 0] + 1, cells[s, 1] + 1, cells[s, 2] + 1
        now = 1 if co._coarse_free(mf, ci, cj, ck, True) else 0
        was = np.int64(mc[ci, cj, ck])
        if now != was:
            mc[ci, cj, ck] = now
            delta += now - was
            changed[nch, 0], changed[nch, 1], changed[nch, 2] = cells[s, 0], cells[s, 1], \
                cells[s, 2]
            nch += 1
    return delta, nch


@njit(inline="always", fastmath=False)
def _cell(mf, thf, base, mc, thc, dc, dinv, cells, moved, one, s):
    ci, cj, ck = cells[s, 0] + 1, cells[s, 1] + 1, cells[s, 2] + 1
    t0, t1, t2 = thc[0, ci, cj, ck], thc[1, ci, cj, ck], thc[2, ci, cj, ck]
    t3, t4, t5 = thc[3, ci, cj, ck], thc[4, ci, cj, ck], thc[5, ci, cj, ck]
    co._cell_coefficients(mf, thf, base, mc, thc, dc, ci, cj, ck)
    dinv[ci, cj, ck] = one / dc[ci, cj, ck]
    same = (t0 == thc[0, ci, cj, ck] and t1 == thc[1, ci, cj, ck]
            and t2 == thc[2, ci, cj, ck] and t3 == thc[3, ci, cj, ck]
            and t4 == thc[4, ci, cj, ck] and t5 == thc[5, ci, cj, ck])
    moved[s] = 0 if same else 1


@njit(parallel=True, cache=True, fastmath=False)
def _coefficients_par(mf, thf, base, mc, thc, dc, dinv, cells, n, moved):
    """:func:`._coarsen.boundary_coefficients` and ``dinv = 1 / d`` on ``cells[:n]``
    (unpadded), cells in parallel (each writes only its own entries); ``moved[s]`` = 1 where
    a ``θ`` of cell s changed (what the next level's coefficients read)."""
    one = dinv.dtype.type(1.0)
    for s in prange(n):
        _cell(mf, thf, base, mc, thc, dc, dinv, cells, moved, one, s)


@njit(cache=True, fastmath=False)
def _coefficients_ser(mf, thf, base, mc, thc, dc, dinv, cells, n, moved):
    """Serial :func:`_coefficients_par` (short lists: a parallel launch costs more)."""
    one = dinv.dtype.type(1.0)
    for s in range(n):
        _cell(mf, thf, base, mc, thc, dc, dinv, cells, moved, one, s)


#: Coefficient lists at least this long are recomputed in parallel (~200 ns per cell at a
#: boundary, ~20 µs per parallel launch).
PARALLEL_MIN_CELLS = 512


def patch_levels(levels: list, cells: np.ndarray) -> bool:
    """Update the coarse levels in place after the fine mask changed at ``cells``.

    Args:
        levels: Built levels (level 0 = the already patched fine level), each coarse one
            non-empty; the caller guarantees no level was dropped for being empty.
        cells: (count, 3) int64 unpadded fine cells containing every changed fine cell
            (duplicates allowed).

    Returns:
        False when a coarse level would become empty (the caller rebuilds instead); the
        levels are then partially patched and must be rebuilt.
    """
    src = np.ascontiguousarray(cells, dtype=np.int64).reshape(-1, 3)
    for l in range(1, len(levels)):
        if len(src) == 0:
            break  # nothing changed on the finer level: this one and those below stay valid
        parent, coarse = levels[l - 1], levels[l]
        if coarse.mark is None:
            coarse.mark = np.zeros(coarse.m.shape, dtype=np.uint8)
        cap = min(27 * len(src), int(np.prod(coarse.shape)))
        masks, coefs = np.empty((max(len(src), 1), 3), np.int64), np.empty((max(cap, 1), 3),
                                                                               np.int64)
        nm, nc = _targets(src, len(src), *coarse.shape, coarse.mark, masks, coefs)
        changed = np.empty_like(masks)
        delta, nch = _masks(parent.m, coarse.m, masks, nm, changed)
        coarse.nfree += int(delta)
        if coarse.nfree <= 0:
            return False
        moved = np.empty(nc, dtype=np.uint8)
        fn = _coefficients_par if nc >= PARALLEL_MIN_CELLS else _coefficients_ser
        fn(parent.m, parent.th, not parent.coarse, coarse.m, coarse.th, coarse.d, coarse.dinv,
           coefs, nc, moved)
        # The cells whose mask or θ changed: what this level's extrapolation lists and the
        # next level's coefficients read.
        src = np.concatenate([changed[:nch], coefs[:nc][moved.view(bool)]])
        _patch_lists(parent, coarse, src)
    return True


def _patch_lists(parent, coarse, cells: np.ndarray) -> None:
    """After a level's patch at ``cells``: its fold lists deferred as after a rebuild, its
    extrapolation lists updated there (:class:`._extrap.KeptExtrapolation`; built in full
    at the first patch after a rebuild, or when their arrays fill up)."""
    ext = coarse.ext
    set_lists(parent, coarse, ext=False)
    if isinstance(ext, ex.Extrapolation):  # built for the masks before this patch
        ext = ex.KeptExtrapolation(ext, coarse.m.size)
    if not (isinstance(ext, ex.KeptExtrapolation) and ext.update(coarse.m, coarse.th, cells)):
        ext = ex.KeptExtrapolation.build(coarse.m, coarse.th)
    coarse.ext = ext
