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
def _plane(m, th, i, k, dst, src, w, cnt, fill):
    # Blocked cells of plane i next to free ones, in C order; with ``fill`` also written from
    # slot k on. Returns the number of such cells in the plane.
    n0, n1, n2 = m.shape
    start = k
    for j in range(n1):
        for l in range(n2):
            if m[i, j, l]:
                continue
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
                        src[k, c] = (ci * n1 + cj) * n2 + ck
                        w[k, c] = 1.0 - 1.0 / th[d, ci, cj, ck]
                    c += 1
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
