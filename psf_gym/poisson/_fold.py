"""Folding the restricted residual of blocked coarse cells as a precomputed sparse scatter.

:func:`._coarsen.fold_blocked` (the dense reference) scans every cell of a coarse level after
each restriction and moves the value of each blocked cell to its free face neighbours. It ran
~10 times per cycle, every time over the whole level (~2 ms of a 3-cycle warm solve at 100³).
Which cells can hold a value and where it goes only change with the masks, so :func:`build`
lists them once per hierarchy build (or patch): the blocked coarse cells with at least one free
child (every other blocked cell receives an exact 0 from the restriction, which the reference
leaves alone too) with their free face neighbours in the reference's order. :func:`apply`
then touches only those cells, with the same arithmetic in the same order: bitwise the
reference's result.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from psf_gym.poisson._planes import Deferred, plane_offsets


class Fold(NamedTuple):
    """Blocked coarse cells that receive restricted residual (flat padded indices).

    Attributes:
        dst: (K,) int64 blocked coarse cells with a free child, in C order.
        nbr: (K, 6) int64 their free face neighbours (first ``cnt`` slots, reference order).
        cnt: (K,) int64 number of free face neighbours (0: the value is just dropped).
    """

    dst: np.ndarray
    nbr: np.ndarray
    cnt: np.ndarray


@njit(cache=True, fastmath=False)
def _has_free_child(m, ci, cj, ck):
    # Children of padded coarse cell c are the padded fine cells 2c - 1 and 2c per axis; on an
    # odd-sized level the second one is the fine ghost layer (mask 0).
    for di in range(2):
        for dj in range(2):
            for dk in range(2):
                if m[2 * ci - 1 + di, 2 * cj - 1 + dj, 2 * ck - 1 + dk]:
                    return True
    return False


@njit(inline="always")
def _plane(m, mc, i, k, dst, nbr, cnt, fill):
    # Listed cells of interior plane i in C order (written from slot k on with ``fill``).
    n1, n2 = mc.shape[1], mc.shape[2]
    start = k
    for j in range(1, n1 - 1):
        for l in range(1, n2 - 1):
            if mc[i, j, l] or not _has_free_child(m, i, j, l):
                continue
            if fill:
                c = 0
                # The reference's neighbour order: axis 0, 1, 2; minus side first.
                for a in range(3):
                    for sg in range(2):
                        step = 1 if sg else -1
                        ni = i + step if a == 0 else i
                        nj = j + step if a == 1 else j
                        nk = l + step if a == 2 else l
                        if mc[ni, nj, nk]:
                            nbr[k, c] = (ni * n1 + nj) * n2 + nk
                            c += 1
                dst[k] = (i * n1 + j) * n2 + l
                cnt[k] = c
            k += 1
    return k - start


@njit(parallel=True, cache=True, fastmath=False)
def _lists(m, mc):
    # Count per plane, then fill from the prefix offsets, both in parallel (C order kept).
    n0 = mc.shape[0]
    counts = np.zeros(n0, np.int64)
    e1 = np.zeros(1, np.int64)
    e2 = np.zeros((1, 6), np.int64)
    for i in prange(1, n0 - 1):  # prange indices are unsigned: keep i signed
        counts[i] = _plane(m, mc, np.int64(i), 0, e1, e2, e1, False)
    offsets = plane_offsets(counts)
    k = offsets[n0]
    dst = np.empty(k, np.int64)
    nbr = np.zeros((k, 6), np.int64)
    cnt = np.zeros(k, np.int64)
    for i in prange(1, n0 - 1):
        _plane(m, mc, np.int64(i), offsets[i], dst, nbr, cnt, True)
    return dst, nbr, cnt


def build(m: np.ndarray, mc: np.ndarray) -> Fold:
    """Lists for a coarse level's padded mask ``mc`` under the finer level's padded mask ``m``.

    Args:
        m: Padded uint8 mask of the finer level (natural layout; ``ceil(n / 2)`` coarsening).
        mc: Padded uint8 mask of the coarse level.
    """
    return Fold(*_lists(m, mc))


@njit(cache=True, fastmath=False)
def _apply(rf, dst, nbr, cnt, weight):
    for c in range(dst.shape[0]):
        d = dst[c]
        v = rf[d]
        if v == 0.0:
            continue
        rf[d] = 0.0
        nf = cnt[c]
        if nf == 0:
            continue
        share = weight * v / nf
        for s in range(nf):
            rf[nbr[c, s]] += share


def apply(rc: np.ndarray, fold: Fold, weight: float) -> None:
    """Fold the restricted residual ``rc`` (padded, C-contiguous, coarse level) in place."""
    _apply(rc.reshape(-1), fold.dst, fold.nbr, fold.cnt, weight)


def fold_level(level, weight: float) -> None:
    """Fold ``level.b`` with the lists of the level's last build or patch (a level made by
    hand, without lists, gets the dense reference :func:`._coarsen.fold_blocked`; so do the
    first applications of :class:`._planes.Deferred` lists, which are built and kept then)."""
    fold = level.fold
    if isinstance(fold, Deferred) and not fold.take_dense():
        fold = level.fold = build(fold.parent_m, level.m)
    if fold is None or isinstance(fold, Deferred):
        from psf_gym.poisson._coarsen import fold_blocked

        fold_blocked(level.b, level.m, weight)
    else:
        apply(level.b, fold, weight)
