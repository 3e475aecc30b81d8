"""Boundary extrapolation of a coarse correction as a precomputed sparse gather.

Before a coarse correction is prolonged, every blocked coarse cell N next to free cells C gets
the mean over them of ``x_C (1 - 1/θ_C)`` (:func:`._coarsen.extrapolate_into_blocked`, the
dense reference). That kernel scans every cell of the level on every prolongation, which made
it ~10% of a cold solve; the cells and weights only change when the mask does, so
:func:`build` lists them once per hierarchy build and :func:`apply` is a gather over the
boundary layer only. Same arithmetic in the same order: bitwise the reference's result.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from psf_gym.poisson._planes import Deferred, plane_offsets


class Extrapolation(NamedTuple):
    """Blocked cells next to free ones and their sources (flat padded indices).

    Attributes:
        dst: (K,) int64 blocked cells that receive a value.
        src: (K, 6) int64 free face neighbours (unused slots: index 0, a ghost corner that
            always holds 0, with weight 0).
        w: (K, 6) float64 weights ``1 - 1/θ`` of those neighbours.
        cnt: (K,) float64 number of free face neighbours (the mean's divisor).
    """

    dst: np.ndarray
    src: np.ndarray
    w: np.ndarray
    cnt: np.ndarray


@njit(inline="always")
def _sources(m, th, i, j, l, src, w, row, fill):
    # The free face neighbours of cell (i, j, l), in the reference's order (axis 0, 1, 2,
    # minus side first); with ``fill`` written into src[row], w[row] from slot 0 on. Returns
    # their number.
    n0, n1, n2 = m.shape
    c = 0
    for a in range(3):
        for sg in range(2):
            step = 1 if sg else -1
            ci = i + step if a == 0 else i
            cj = j + step if a == 1 else j
            ck = l + step if a == 2 else l
            if ci < 0 or cj < 0 or ck < 0 or ci >= n0 or cj >= n1 or ck >= n2:
                continue
            if m[ci, cj, ck] == 0:
                continue
            if fill:
                d = 2 * a + (1 - sg)  # the face of C that sees N
                src[row, c] = (ci * n1 + cj) * n2 + ck
                w[row, c] = 1.0 - 1.0 / th[d, ci, cj, ck]
            c += 1
    return c


@njit(inline="always")
def _plane(m, th, i, k, dst, src, w, cnt, fill):
    # Blocked cells of plane i next to free ones, in C order; with ``fill`` also written from
    # slot k on. Returns the number of such cells in the plane.
    n1, n2 = m.shape[1], m.shape[2]
    start = k
    for j in range(n1):
        for l in range(n2):
            if m[i, j, l]:
                continue
            c = _sources(m, th, i, j, l, src, w, k, fill)
            if c:
                if fill:
                    dst[k] = (i * n1 + j) * n2 + l
                    cnt[k] = c
                k += 1
    return k - start


@njit(parallel=True, cache=True, fastmath=False)
def _lists(m, th):
    # Two parallel passes over the planes: count, then fill from each plane's prefix offset
    # (the lists come out in C order, as a serial scan would make them).
    n0 = m.shape[0]
    counts = np.zeros(n0, np.int64)
    e1 = np.zeros(1, np.int64)
    e2 = np.zeros((1, 6), np.int64)
    e3 = np.zeros((1, 6))
    e4 = np.zeros(1)
    for i in prange(n0):  # prange indices are unsigned: i +- 1 needs a signed i
        counts[i] = _plane(m, th, np.int64(i), 0, e1, e2, e3, e4, False)
    offsets = plane_offsets(counts)
    k = offsets[n0]
    dst = np.empty(k, np.int64)
    src = np.zeros((k, 6), np.int64)
    w = np.zeros((k, 6))
    cnt = np.zeros(k)
    for i in prange(n0):
        _plane(m, th, np.int64(i), offsets[i], dst, src, w, cnt, True)
    return dst, src, w, cnt


def build(m: np.ndarray, th: np.ndarray) -> Extrapolation:
    """Lists for a coarse level's padded uint8 mask ``m`` and boundary distances ``th``."""
    return Extrapolation(*_lists(m, th))


@njit(cache=True, fastmath=False)
def _apply(xf, dst, src, w, cnt):
    for c in range(dst.shape[0]):
        acc = 0.0
        for s in range(6):
            acc += xf[src[c, s]] * w[c, s]
        xf[dst[c]] = acc / cnt[c]


def apply(x: np.ndarray, ext: Extrapolation) -> None:
    """Write the extrapolated values into the blocked cells of the padded C-contiguous ``x``."""
    _apply(x.reshape(-1), ext.dst, ext.src, ext.w, ext.cnt)


def apply_level(level) -> None:
    """:func:`apply` on a coarse level's ``x`` with its lists (built by ``Hierarchy.build``;
    a level made by hand, without lists, gets them built from its current mask, uncached;
    :class:`._planes.Deferred` lists run the dense kernel first, then are built and kept)."""
    ext = level.ext
    if isinstance(ext, Deferred):
        if ext.take_dense():
            from psf_gym.poisson import _coarsen as co

            if level.parallel:
                co.extrapolate_into_blocked(level.x, level.m, level.th)
            else:
                co.extrapolate_into_blocked_ser(level.x, level.m, level.th)
            return
        ext = level.ext = build(level.m, level.th)
    elif ext is None:
        ext = build(level.m, level.th)
    apply(level.x, ext)


class KeptExtrapolation:
    """:class:`Extrapolation` lists kept exact through hierarchy patches, in no fixed order.

    Each entry writes its own blocked cell and reads only free ones, so the entries commute:
    any order gives the reference's result bitwise. A patch (:func:`._patch.patch_levels`)
    then re-derives only the entries of the cells whose mask or ``θ`` changed and of their
    face neighbours (:meth:`update`), instead of the dense first application and a rebuild
    that every patch cost before (100³ moving scene, level 1: ~11,000 entries, 0.06 ms to
    apply against 0.28 ms dense). Removed entries are filled from the end of the arrays;
    ``slot`` maps a flat padded cell to its entry (-1: none).

    Attributes:
        n: Number of live entries (the first ``n`` rows of the arrays).
    """

    __slots__ = ("_cnt", "_dst", "_src", "_w", "n", "slot")

    def __init__(self, ext: Extrapolation, size: int) -> None:
        k = len(ext.dst)
        cap = 2 * k + 256
        self._dst = np.zeros(cap, np.int64)
        self._src = np.zeros((cap, 6), np.int64)
        self._w = np.zeros((cap, 6))
        self._cnt = np.zeros(cap)
        self._dst[:k], self._src[:k], self._w[:k], self._cnt[:k] = ext
        self.slot = np.full(size, -1, np.int64)
        self.slot[ext.dst] = np.arange(k)
        self.n = k

    @classmethod
    def build(cls, m: np.ndarray, th: np.ndarray) -> KeptExtrapolation:
        """Lists of the padded mask ``m`` and boundary distances ``th`` (as :func:`build`)."""
        return cls(build(m, th), m.size)

    @property
    def dst(self) -> np.ndarray:
        """(n,) live entries' blocked cells (views, as :attr:`Extrapolation.dst`)."""
        return self._dst[: self.n]

    @property
    def src(self) -> np.ndarray:
        """(n, 6) their free face neighbours."""
        return self._src[: self.n]

    @property
    def w(self) -> np.ndarray:
        """(n, 6) the neighbours' weights."""
        return self._w[: self.n]

    @property
    def cnt(self) -> np.ndarray:
        """(n,) the mean's divisors."""
        return self._cnt[: self.n]

    def __iter__(self):
        """(dst, src, w, cnt), as an :class:`Extrapolation` unpacks."""
        return iter((self.dst, self.src, self.w, self.cnt))

    def update(self, m: np.ndarray, th: np.ndarray, cells: np.ndarray) -> bool:
        """Re-derive the entries of ``cells`` ((k, 3) unpadded) and their face neighbours
        from the current ``m`` and ``th``. False when the arrays are full: the lists are then
        partly updated and must be rebuilt (:meth:`build`)."""
        cells = np.ascontiguousarray(cells, dtype=np.int64).reshape(-1, 3)
        n = _update(m, th, cells, self._dst, self._src, self._w, self._cnt, self.slot, self.n)
        if n < 0:
            return False
        self.n = int(n)
        return True


@njit(cache=True, fastmath=False)
def _update(m, th, cells, dst, src, w, cnt, slot, n):
    n0, n1, n2 = m.shape
    cap = dst.shape[0]
    srow, wrow = np.zeros((1, 6), np.int64), np.zeros((1, 6))
    for c in range(cells.shape[0]):
        for d in range(7):  # the cell, then its face neighbours
            i, j, l = cells[c, 0] + 1, cells[c, 1] + 1, cells[c, 2] + 1
            if d > 0:
                a, step = (d - 1) // 2, 1 if d & 1 == 0 else -1
                i += step if a == 0 else 0
                j += step if a == 1 else 0
                l += step if a == 2 else 0
            if i < 0 or j < 0 or l < 0 or i >= n0 or j >= n1 or l >= n2:
                continue
            f = (i * n1 + j) * n2 + l
            e = slot[f]
            k = 0 if m[i, j, l] else _sources(m, th, i, j, l, srow, wrow, 0, True)
            if k:
                if e < 0:
                    if n == cap:
                        return -1
                    e = n
                    slot[f] = e
                    n += 1
                dst[e] = f
                cnt[e] = k
                for s in range(6):  # unused slots: ghost corner 0 with weight 0
                    src[e, s] = srow[0, s] if s < k else 0
                    w[e, s] = wrow[0, s] if s < k else 0.0
            elif e >= 0:  # no longer listed: the last entry takes its place
                n -= 1
                if e != n:
                    dst[e], cnt[e] = dst[n], cnt[n]
                    for s in range(6):
                        src[e, s], w[e, s] = src[n, s], w[n, s]
                    slot[dst[e]] = e
                slot[f] = -1
    return n
