"""Listing the shell of :mod:`._shell`: the free cells within a city-block radius of the
changed cells, as flat split-layout indices with their k neighbours, red cells first.

:func:`shell_lists` marks, row by row, the k-intervals that the changed cells' balls cover
(bits of uint64 words per row);
:func:`dilate` (breadth first, stopping at a cell cap) with :func:`flat_cells` lists the same
cells for a large change, where the row marks would redo overlapping balls many times.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from psf_gym.poisson._split_io import _pos


@njit(cache=True, fastmath=False)
def dilate(idx, count, mark, radius, out):
    """Cells within city-block distance ``radius`` of ``idx[:count]``, breadth first (with
    :func:`flat_cells`, the lists of :func:`shell_lists` for a large change).

    Args:
        idx: (cap, 3) int64 padded natural indices of the changed cells.
        count: Number of them.
        mark: Padded uint8 array, 0 on entry; the listed cells are left marked 1 (clear them
            with :func:`unmark`).
        radius: Dilation [cells].
        out: (cap_out, 3) int64 output.

    Returns:
        Number of cells listed, or -1 when they do not fit in ``out`` (the marks of those
        listed are still set).
    """
    n0, n1, n2 = mark.shape[0] - 2, mark.shape[1] - 2, mark.shape[2] - 2
    cap = out.shape[0]
    n = 0
    for c in range(count):
        i, j, k = idx[c, 0], idx[c, 1], idx[c, 2]
        if mark[i, j, k] == 0:
            if n == cap:
                return -1
            mark[i, j, k] = 1
            out[n, 0], out[n, 1], out[n, 2] = i, j, k
            n += 1
    start = 0
    for _ in range(radius):
        end = n
        for c in range(start, end):
            i, j, k = out[c, 0], out[c, 1], out[c, 2]
            for d in range(6):
                a, b, e = i, j, k
                if d == 0:
                    a -= 1
                elif d == 1:
                    a += 1
                elif d == 2:
                    b -= 1
                elif d == 3:
                    b += 1
                elif d == 4:
                    e -= 1
                else:
                    e += 1
                if a < 1 or a > n0 or b < 1 or b > n1 or e < 1 or e > n2 or mark[a, b, e]:
                    continue
                if n == cap:
                    return -1
                mark[a, b, e] = 1
                out[n, 0], out[n, 1], out[n, 2] = a, b, e
                n += 1
        start = end
    return n


@njit(cache=True, fastmath=False)
def unmark(mark, cells, n):
    """Reset the marks of ``cells[:n]`` to 0."""
    for c in range(n):
        mark[cells[c, 0], cells[c, 1], cells[c, 2]] = 0


@njit(cache=True, fastmath=False)
def flat_cells(cells, n, m, lin, kn):
    """Flat split-layout indices of the free cells of ``cells[:n]``, red (even i + j + k)
    first.

    Args:
        cells: (cap, 3) padded natural indices.
        n: Number of cells.
        m: Split uint8 mask (see ``_split``).
        lin: (cap,) int64 output: each free cell's index into ``x.ravel()``.
        kn: (cap, 2) int64 output: the indices of its two k neighbours (the other half).

    Returns:
        (number of red cells, number of free cells).
    """
    count = 0
    for color in range(2):
        if color == 1:
            red = count
        for c in range(n):
            i, j, kp = cells[c, 0], cells[c, 1], cells[c, 2]
            if (i + j + kp) & 1 != color:
                continue
            count = _list_cell(m, i, j, kp, lin, kn, count)
    return red, count


@njit(inline="always")
def _list_cell(m, i, j, kp, lin, kn, listed):
    # Append padded natural cell (i, j, kp) to the lists if it is free: its flat split index
    # and those of its two k neighbours (the other half). Returns the new list length.
    par, q = _pos(kp)
    if not m[par, i, j, q]:
        return listed
    d1, d2, d3 = m.shape[1], m.shape[2], m.shape[3]
    pl, ql = _pos(kp - 1)
    pr, qr = _pos(kp + 1)
    lin[listed] = ((par * d1 + i) * d2 + j) * d3 + q
    kn[listed, 0] = ((pl * d1 + i) * d2 + j) * d3 + ql
    kn[listed, 1] = ((pr * d1 + i) * d2 + j) * d3 + qr
    return listed + 1


_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_EVEN = np.uint64(0x5555555555555555)  # the even bit positions (k = 64 w + b: k's parity)
_ODD = np.uint64(0xAAAAAAAAAAAAAAAA)
_M2, _M4 = np.uint64(0x3333333333333333), np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_ONE = np.uint64(1)
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)


def _debruijn_table() -> np.ndarray:
    # bit b of a one-bit word w: table[(w * _DEBRUIJN mod 2^64) >> 58] = b
    table = np.zeros(64, np.int64)
    for b in range(64):
        table[((1 << b) * int(_DEBRUIJN) % (1 << 64)) >> 58] = b
    return table


_DEBRUIJN_BIT = _debruijn_table()


def row_words(n2: int) -> int:
    """uint64 words per row of the bit marks of :func:`shell_lists` (padded k 0 .. n2 + 1)."""
    return (n2 + 2 + 63) // 64


@njit(inline="always")
def _popcount(v):
    v = v - ((v >> _ONE) & _EVEN)
    v = (v & _M2) + ((v >> np.uint64(2)) & _M2)
    v = (v + (v >> np.uint64(4))) & _M4
    return np.int64((v * _H01) >> np.uint64(56))


@njit(inline="always")
def _mark_interval(words, lo, hi):
    # Set bits lo..hi (padded k) of one row's words; returns how many were newly set.
    new = 0
    for w in range(lo >> 6, (hi >> 6) + 1):
        s = max(lo, 64 * w) - 64 * w
        e = min(hi, 64 * w + 63) - 64 * w
        msk = (_ALL >> np.uint64(63 - (e - s))) << np.uint64(s)
        new += _popcount(msk & ~words[w])
        words[w] |= msk
    return new


@njit(cache=True, fastmath=False)
def shell_lists(idx, count, radius, n0, n1, n2, m, bits, rows, lin, kn, cap):
    """The free cells within city-block distance ``radius`` of ``idx[:count]``, as the
    split-layout lists of :func:`flat_cells` (red first), built row by row.

    Each changed cell marks, in every row (i, j) within ``radius`` of it, the k-interval that
    its city-block ball covers there, as bits of that row's uint64 words (one masked OR per
    word, the newly set bits counted by popcount); the touched rows are then read word by
    word, each colour's set bits lowest first. Same cells as :func:`dilate` (the ball clipped
    to the grid box: city-block paths stay in the box) followed by :func:`flat_cells`,
    without the breadth-first queue (100³ moving scene, ~200 changed cells, radius 6: 0.88 ms
    for those two; 0.42-0.48 ms with a byte per cell, session 16's marks).

    Args:
        idx: (cap, 3) int64 padded natural indices of the changed cells.
        count: Number of them.
        radius: Dilation [cells].
        n0, n1, n2: Interior grid shape.
        m: Split uint8 mask (see ``_split``).
        bits: (n0 + 2, n1 + 2, :func:`row_words` (n2)) uint64, 0 on entry and on return.
        rows: (>= (n0 + 2) * (n1 + 2), 2) int64 scratch: the touched rows.
        lin, kn: Outputs as in :func:`flat_cells` (at least ``cap`` entries).
        cap: Most shell cells (free or not) to accept.

    Returns:
        (number of red cells, number of free cells), or (-1, -1) when the shell has more than
        ``cap`` cells (nothing listed).
    """
    nw = bits.shape[2]
    nrows = 0
    total = 0
    for c in range(count):
        i0, j0, k0 = idx[c, 0], idx[c, 1], idx[c, 2]
        for i in range(max(1, i0 - radius), min(n0, i0 + radius) + 1):
            rem = radius - abs(i - i0)
            for j in range(max(1, j0 - rem), min(n1, j0 + rem) + 1):
                r = rem - abs(j - j0)
                words = bits[i, j]
                fresh = True
                for w in range(nw):
                    if words[w] != 0:
                        fresh = False
                        break
                if fresh:
                    rows[nrows, 0], rows[nrows, 1] = i, j
                    nrows += 1
                total += _mark_interval(words, max(1, k0 - r), min(n2, k0 + r))
        if total > cap:
            break  # too large: stop marking (a large change would mark most of the grid)
    listed = 0
    red = 0
    if total <= cap:
        for color in range(2):
            if color == 1:
                red = listed
            for r in range(nrows):
                i, j = rows[r, 0], rows[r, 1]
                # this colour's cells of the row: padded k of parity color + i + j
                parity = _EVEN if ((color + i + j) & 1) == 0 else _ODD
                for w in range(nw):
                    v = bits[i, j, w] & parity
                    while v != 0:
                        low = v & (~v + _ONE)
                        kp = 64 * w + _DEBRUIJN_BIT[(low * _DEBRUIJN) >> np.uint64(58)]
                        listed = _list_cell(m, i, j, kp, lin, kn, listed)
                        v ^= low
    for r in range(nrows):
        bits[rows[r, 0], rows[r, 1], :] = 0
    if total > cap:
        return -1, -1
    return red, listed
