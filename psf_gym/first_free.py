"""The first free layer of a mask as per-row lists, kept between builds: its mean in a gather.

The interior extension (:mod:`psf_gym.interior`) scales its negative layers by ``g``, the
mean of h over the *first free layer*: the free cells with a blocked 6-neighbour in the grid.
:func:`psf_gym.interior._first_free_mean` finds them by reading the whole mask and the whole
of h (0.37 ms at 100³ on 2 threads), although a moving scene's layer holds ~44,000 of the
million cells and changes in a few hundred rows a step. :class:`FirstFreeRows` keeps, for
every row (i, j), the ascending k of its first-free cells, and :meth:`FirstFreeRows.update`
recomputes only the rows whose layer can have changed: a cell's membership depends on its
own row and the rows (i±1, j), (i, j±1), so a row is recomputed when it or one of those four
differs between the two masks.

:meth:`FirstFreeRows.mean` adds the listed values in exactly the order of the dense kernel:
per i-slab, the cells on a grid face of the slab's rows (every cell of a row at a j or i face,
the two end cells of the others) into the slab total in (j, k) order, every other cell into a
per-k accumulator in j order, the accumulators into the total in k order, then the slab
totals in i order. The dense kernel's non-members add ``h·0.0``, which leaves a sum of finite
values unchanged, so the mean is the dense kernel's bit for bit (tested) for finite h. The
gather reads about a quarter of h's cache lines out of order, so in the step it waits on
memory more than the streaming pass: the field stage as a whole gained 1.04-1.09x
(``benchmarks/bench_wrapper.py``, its field-stage line).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(inline="always")
def _touches_blocked(free, i, j, k):
    nx, ny, nz = free.shape
    return ((i > 0 and not free[i - 1, j, k]) or (i < nx - 1 and not free[i + 1, j, k])
            or (j > 0 and not free[i, j - 1, k]) or (j < ny - 1 and not free[i, j + 1, k])
            or (k > 0 and not free[i, j, k - 1]) or (k < nz - 1 and not free[i, j, k + 1]))


@nb.njit(inline="always")
def _slab_sums(total, count, acc, hits):
    # A slab's face-cell total, then its per-k accumulators in k order (the dense kernel's
    # order: both means share these two steps so that they add in the same order).
    for k in range(acc.shape[0]):
        total += acc[k]
        count += hits[k]
    return total, count


@nb.njit(inline="always")
def _ordered_mean(sums, counts):
    # The slab totals in i order.
    total = 0.0
    count = 0.0
    for i in range(sums.shape[0]):
        total += sums[i]
        count += counts[i]
    return total / count if count else 0.0


@nb.njit(inline="always")
def _row(free, i, j, cnt, ks):
    n = 0
    for k in range(free.shape[2]):
        if free[i, j, k] and _touches_blocked(free, i, j, k):
            ks[i, j, n] = k
            n += 1
    cnt[i, j] = n


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _build(free, cnt, ks):
    """Every row's list (``free``: uint8 view of the bool mask)."""
    for i in nb.prange(free.shape[0]):
        for j in range(free.shape[1]):
            _row(free, i, j, cnt, ks)


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _update(free, planes, rows, cnt, ks):
    """The lists of the rows of ``planes`` (ascending, distinct) that differ or have a face
    neighbour row that differs; ``rows`` (nx, ny) uint8 marks the differing rows."""
    nx, ny = rows.shape
    for n in nb.prange(planes.shape[0]):
        i = planes[n]
        for j in range(ny):
            if (rows[i, j] or (i > 0 and rows[i - 1, j]) or (i < nx - 1 and rows[i + 1, j])
                    or (j > 0 and rows[i, j - 1]) or (j < ny - 1 and rows[i, j + 1])):
                _row(free, i, j, cnt, ks)


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _mean(h, cnt, ks):
    nx, ny, nz = h.shape
    sums = np.zeros(nx)
    counts = np.zeros(nx)
    for i in nb.prange(nx):
        total = 0.0
        count = 0.0
        acc = np.zeros(nz)
        hits = np.zeros(nz)
        for j in range(ny):
            inner = 0 < i < nx - 1 and 0 < j < ny - 1
            for t in range(cnt[i, j]):
                k = ks[i, j, t]
                if inner and 0 < k < nz - 1:
                    acc[k] += h[i, j, k]
                    hits[k] += 1.0
                else:
                    total += h[i, j, k]
                    count += 1.0
        sums[i], counts[i] = _slab_sums(total, count, acc, hits)
    return _ordered_mean(sums, counts)


class FirstFreeRows:
    """The first free layer of the mask given to the constructor or the last :meth:`update`."""

    def __init__(self, free: np.ndarray) -> None:
        """Lists of ``free`` (C-contiguous 3-D bool)."""
        nx, ny, nz = free.shape
        self.shape = free.shape
        self.cnt = np.empty((nx, ny), dtype=np.int32)
        self.ks = np.empty(free.shape, dtype=np.int16 if nz <= 32767 else np.int32)
        _build(free.view(np.uint8), self.cnt, self.ks)

    def update(self, free: np.ndarray, planes: np.ndarray, rows: np.ndarray) -> None:
        """Follow the mask to ``free``, which differs from the last one only in the rows
        marked in ``rows`` ((nx, ny) uint8), all of them in the i-planes ``planes``
        (ascending)."""
        near = np.unique(np.concatenate([planes - 1, planes, planes + 1]))
        near = near[(near >= 0) & (near < self.shape[0])]
        _update(free.view(np.uint8), near, rows, self.cnt, self.ks)

    @property
    def size(self) -> int:
        """Number of first-free cells."""
        return int(self.cnt.sum())

    def mean(self, h: np.ndarray) -> float:
        """Mean of ``h`` ((nx, ny, nz) float64) over the layer (0.0 if it is empty): bitwise
        :func:`psf_gym.interior._first_free_mean` of the mask for finite ``h``."""
        return float(_mean(h, self.cnt, self.ks))
