"""Layer labels of the occupied cells, kept between builds and updated where the mask changed.

The interior extension (:mod:`psf_gym.interior`) labels every occupied cell with its 6-connected
(city-block) distance to the free set, capped at ``cap``. In a moving scene a step changes a
few hundred cells of a 100³ mask, yet the full transform costs three passes over the grid.
:class:`LayerLabels` keeps the labels of the last mask and recomputes them only in the box
``B`` = (bounding box of the changed cells) ⊕ ``cap``, clipped to the grid:

* No label outside ``B`` changes: a label is ``min(cap, d(c, free))``, and a cell outside
  ``B`` lies more than ``cap`` cells from every changed cell along some axis, so the free
  cells within distance < ``cap`` of it are the same before and after.
* Inside ``B`` the same separable min-plus passes as the full transform run on ``B`` plus a
  one-cell ring, seeded with 0 on free cells, ``cap`` on occupied ones and the (unchanged,
  exact) old labels on the ring. Every seed value bounds its cell's label from above, so no
  result falls below the true label; and a shortest path from a cell of ``B`` to its nearest
  free cell either stays in the box or leaves it through a ring cell whose label carries the
  rest of the path. The result is the full transform's, bit for bit (integers; tested).

The moving-obstacle scene at 100³ changes ~220 cells a step, in a box that with its ``cap``
margin covers ~21% of the grid. A change whose box exceeds :data:`FULL_FRACTION` of the grid
runs the full transform.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from psf_gym._mask_diff import differing_planes
from psf_gym.errors import InvalidParameterError
from psf_gym.first_free import FirstFreeRows

FULL_FRACTION = 0.5
"""Largest box (fraction of the grid's cells) that is updated instead of recomputed."""

_X_BLOCKS = 4
"""Blocks of j rows that the x pass of :func:`_layers` runs in parallel (each walks all of i)."""


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _layers_x(free, cap, label):
    """Labels before the y and z passes of :func:`_layers`: init and the x pass."""
    nx, ny, nz = free.shape
    c, zero = np.int16(cap), np.int16(0)
    for i in nb.prange(nx):
        for j in range(ny):
            for k in range(nz):
                label[i, j, k] = zero if free[i, j, k] else c
    for b in nb.prange(_X_BLOCKS):
        _x_pass(label, b * ny // _X_BLOCKS, (b + 1) * ny // _X_BLOCKS)


@nb.njit(inline="always")
def _x_pass(label, j0, j1):
    # The forward and backward sweeps along axis 0 over the rows j0 <= j < j1.
    nx, nz = label.shape[0], label.shape[2]
    one = np.int16(1)
    for i in range(1, nx):
        for j in range(j0, j1):
            for k in range(nz):
                label[i, j, k] = min(label[i, j, k], np.int16(label[i - 1, j, k] + one))
    for i in range(nx - 2, -1, -1):
        for j in range(j0, j1):
            for k in range(nz):
                label[i, j, k] = min(label[i, j, k], np.int16(label[i + 1, j, k] + one))


@nb.njit(inline="always")
def _layers_yz(label, i, run):
    # The y and z passes of slab i (``run``: an (nz,) int16 buffer).
    ny, nz = label.shape[1], label.shape[2]
    one = np.int16(1)
    # y: the running minimum is carried in a separate row buffer; reading it back from the
    # row just written kept the loop scalar (7.6x slower, this pass alone at 100³).
    for k in range(nz):
        run[k] = label[i, 0, k]
    for j in range(1, ny):
        cur = label[i, j]
        for k in range(nz):
            v = min(cur[k], np.int16(run[k] + one))
            run[k] = v
            cur[k] = v
    for k in range(nz):
        run[k] = label[i, ny - 1, k]
    for j in range(ny - 2, -1, -1):
        cur = label[i, j]
        for k in range(nz):
            v = min(cur[k], np.int16(run[k] + one))
            run[k] = v
            cur[k] = v
    for k in range(1, nz):
        for j in range(ny):
            label[i, j, k] = min(label[i, j, k], np.int16(label[i, j, k - 1] + one))
    for k in range(nz - 2, -1, -1):
        for j in range(ny):
            label[i, j, k] = min(label[i, j, k], np.int16(label[i, j, k + 1] + one))


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _layers_slabs(label):
    for i in nb.prange(label.shape[0]):
        _layers_yz(label, i, np.empty(label.shape[2], dtype=np.int16))


def _layers(free, cap, label):
    """6-connected (city-block) distance of each occupied cell to the free set, capped at
    ``cap``; 0 on free cells (``label``: int16).

    The L1 metric is separable: the exact capped transform is three 1-D min-plus passes with
    the kernel |δ|, each a forward and a backward sweep of ``d = min(d, d_prev + 1)``. The x
    pass (:func:`_layers_x`) runs along i over contiguous blocks of rows (SIMD loops, no
    branch), the :data:`_X_BLOCKS` blocks of j in parallel; the y and z passes stay inside
    one i-slab, slabs in parallel; the y pass carries its running row in a buffer (SIMD), and
    the z sweep follows the contiguous axis, so it walks k outermost and the ny rows of a
    slab are independent chains. Same labels as two raster sweeps over the
    half-neighbourhoods, which branched on every cell (1.9x slower at 100³, the pass alone,
    warm cache). Capping inside the passes is exact: a minimum below ``cap`` is reached
    through terms that are all below ``cap``. Integer minima: the labels do not depend on
    the thread count.
    """
    _layers_x(free, cap, label)
    _layers_slabs(label)


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _plane_extents(a, b, planes, ext, rows):
    """``ext[n]`` = (j0, j1, k0, k1), the inclusive extent of the differing cells of plane
    ``planes[n]`` of the uint8 masks ``a`` and ``b`` (j1 = -1: none); ``rows[i, j]`` = 1 for
    each differing row of those planes (other entries untouched)."""
    ny, nz = a.shape[1], a.shape[2]
    for n in nb.prange(planes.shape[0]):
        i = planes[n]
        j0, j1, k0, k1 = ny, -1, nz, -1
        for j in range(ny):
            ra, rb = a[i, j], b[i, j]
            d = np.uint8(0)
            for k in range(nz):
                d |= ra[k] ^ rb[k]
            if d:
                rows[i, j] = 1
                j0, j1 = min(j0, j), j
                for k in range(nz):
                    if ra[k] != rb[k]:
                        k0 = min(k0, k)
                        k1 = max(k1, k)
        ext[n, 0], ext[n, 1], ext[n, 2], ext[n, 3] = j0, j1, k0, k1


def _changed(a: np.ndarray, b: np.ndarray):
    """Where the bool masks ``a`` and ``b`` (same shape, C-contiguous) differ: None if
    nowhere, else ``(lo (3,), hi (3,))``, the half-open bounding box of the differing cells,
    the differing i-planes (ascending) and the (nx, ny) uint8 flags of the differing rows."""
    planes = np.flatnonzero(differing_planes(a, b))
    if planes.size == 0:
        return None
    ext = np.empty((planes.size, 4), dtype=np.int64)
    rows = np.zeros(a.shape[:2], dtype=np.uint8)
    _plane_extents(a.view(np.uint8), b.view(np.uint8), planes, ext, rows)
    lo = np.array([planes[0], ext[:, 0].min(), ext[:, 2].min()], dtype=np.int64)
    hi = np.array([planes[-1] + 1, ext[:, 1].max() + 1, ext[:, 3].max() + 1], dtype=np.int64)
    return (lo, hi), planes, rows


def _changed_box(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Half-open bounding box ``(lo (3,), hi (3,))`` of the cells where the bool masks ``a``
    and ``b`` (same shape, C-contiguous) differ, or None if they are equal."""
    diff = _changed(a, b)
    return None if diff is None else diff[0]


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _seed(free, label, sub, lo, blo, bhi, cap):
    """``sub`` (the box ``E`` at ``lo``): the old labels, then 0 / ``cap`` on the free /
    occupied cells of ``B`` = [blo, bhi) (the ring ``E`` minus ``B`` keeps the old labels);
    then the x pass along axis 0, :data:`_X_BLOCKS` blocks of rows in parallel."""
    ex, ey, ez = sub.shape
    c = np.int16(cap)
    # (Scalars, not array reads, inside the loops: a load that might alias the stores
    # kept them scalar, 8x slower.)
    i0, j0, k0 = lo[0], lo[1], lo[2]
    bi0, bj0, bk0, bi1, bj1, bk1 = blo[0], blo[1], blo[2], bhi[0], bhi[1], bhi[2]
    for a in nb.prange(ex):
        i = i0 + a
        for b in range(ey):
            j = j0 + b
            src, dst = label[i, j, k0:k0 + ez], sub[a, b]
            for d in range(ez):
                dst[d] = src[d]
            if bi0 <= i < bi1 and bj0 <= j < bj1:
                fr, part = free[i, j, bk0:bk1], dst[bk0 - k0:bk1 - k0]
                for d in range(part.shape[0]):
                    part[d] = c * np.int16(not fr[d])
    for blk in nb.prange(_X_BLOCKS):
        _x_pass(sub, blk * ey // _X_BLOCKS, (blk + 1) * ey // _X_BLOCKS)


class LayerLabels:
    """Capped city-block labels of the last mask passed to :meth:`labels`, updated in a box.

    One instance per sequence of related masks (a :class:`~psf_gym.pipeline.PSFPipeline`
    owns one). Pickles without its cache.
    """

    def __init__(self) -> None:
        self._free: np.ndarray | None = None
        self._label: np.ndarray | None = None
        self._first: FirstFreeRows | None = None
        self._cap = -1
        self.last_update = "none"  # "full", "box" or "same": what the last call did

    def reset(self) -> None:
        """Forget the cached mask: the next :meth:`labels` runs the full transform."""
        self._free = self._label = self._first = None
        self._cap = -1

    def first_free_mean(self, h: np.ndarray) -> float:
        """Mean of ``h`` over the first free layer of the last mask given to :meth:`labels`
        (its free cells with a blocked 6-neighbour in the grid), from the layer's row lists
        kept with the labels (:mod:`psf_gym.first_free`): bitwise
        :func:`psf_gym.interior._first_free_mean` for finite ``h``.

        Raises:
            InvalidParameterError: If no mask was labelled yet or ``h`` does not fit it.
        """
        if self._first is None:
            raise InvalidParameterError("first_free_mean needs a mask: call labels() first")
        if h.shape != self._first.shape or h.dtype != np.float64:
            raise InvalidParameterError(
                f"h must be a float64 array of the mask's shape {self._first.shape}, got "
                f"{h.dtype} {h.shape}")
        return self._first.mean(h)

    def __getstate__(self) -> dict:
        return {}  # the cache is rebuilt by the first call after unpickling

    def __setstate__(self, state: dict) -> None:
        self.__init__()

    def labels(self, free: np.ndarray, cap: int) -> np.ndarray:
        """int16 labels of ``free`` (C-contiguous bool (nx, ny, nz)): 0 on free cells, the
        city-block distance to the free set, capped at ``cap``, on occupied ones.

        The array is this object's: valid until the next call, not to be written to.

        Raises:
            InvalidParameterError: If ``cap`` is outside 1..32767 or ``free`` is not a 3-D
                C-contiguous bool array.
        """
        if int(cap) != cap or not 1 <= cap <= np.iinfo(np.int16).max:
            raise InvalidParameterError(f"cap must be an integer in [1, 32767], got {cap}")
        if free.dtype != np.bool_ or free.ndim != 3 or not free.flags.c_contiguous:
            raise InvalidParameterError(
                f"free must be a C-contiguous 3-D bool array, got {free.dtype} {free.shape}")
        cap = int(cap)
        old, label = self._free, self._label
        if old is None or old.shape != free.shape or cap != self._cap:
            label = np.empty(free.shape, dtype=np.int16)
            _layers(free, cap, label)
            self._label, self._cap, self.last_update = label, cap, "full"
            self._free = free.copy()
            self._first = FirstFreeRows(free)
            return label
        diff = _changed(old, free)
        if diff is None:
            self.last_update = "same"
            return label
        box, planes, rows = diff
        self._first.update(free, planes, rows)
        shape = np.array(free.shape, dtype=np.int64)
        blo = np.maximum(box[0] - cap, 0)
        bhi = np.minimum(box[1] + cap, shape)
        if np.prod(bhi - blo) > FULL_FRACTION * free.size:
            _layers(free, cap, label)
            self.last_update = "full"
        else:
            lo, hi = np.maximum(blo - 1, 0), np.minimum(bhi + 1, shape)
            sub = np.empty(tuple(hi - lo), dtype=np.int16)
            _seed(free, label, sub, lo, blo, bhi, cap)
            _layers_slabs(sub)
            inner = tuple(slice(a, b) for a, b in zip(blo - lo, bhi - lo, strict=True))
            label[tuple(slice(a, b) for a, b in zip(blo, bhi, strict=True))] = sub[inner]
            self.last_update = "box"
        np.copyto(old, free)
        return label
