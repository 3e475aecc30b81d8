"""Negative extension of a Poisson solution into the buffered obstacles.

The Poisson solve sets h = 0 on every occupied cell, so inside a buffered obstacle the C¹
spline field is flat: h = 0 and ∇h = 0. A sample that ends up there (a moving obstacle
closing in faster than any certified escape, or a start inside the buffer) gives the filter
no direction to recover along, and the CBF row ḣ ≥ −α·h degenerates to 0 ≥ 0.

:func:`extend_interior` replaces the occupied cells' zeros by ``−k·g`` for the k-th layer of
occupied cells (6-connected distance to the free set, capped at ``layers``), g the mean
value of the first free layer: an odd, roughly slope-matched continuation of h across the
boundary. Every occupied coefficient stays ≤ 0, so the discrete guarantee is untouched —
the quadratic B-spline weights are nonnegative, hence h(y) > 0 still needs a positive, i.e.
free, coefficient in y's footprint — while ∇h inside now points back to free space and a
sample with h < 0 gets the recovery row ∇hᵀJv ≥ α|h|.

Only scenes with moving obstacles use it (``PSFSafetyWrapper``): there an obstacle can push
a sample into the buffer, and without a direction the arm stays put until contact. In a
static scene nothing pushes the samples in, and the kink the extension puts at the zero
level raises the local curvature bound there, which can leave a sample resting at h = 0
with no certified velocity but braking.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from psf_gym.errors import InvalidParameterError
from psf_gym.poisson._threads import kernel_threads

#: Occupied layers [cells] that get a negative value; deeper cells keep the last one.
INTERIOR_LAYERS = 8


_X_BLOCKS = 4
"""Blocks of j rows that the x pass of :func:`_layers` runs in parallel (each walks all of i)."""


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _layers_x(free, cap, label):
    """Labels before the y and z passes of :func:`_layers`: init and the x pass."""
    nx, ny, nz = free.shape
    c, one, zero = np.int16(cap), np.int16(1), np.int16(0)
    for i in nb.prange(nx):
        for j in range(ny):
            for k in range(nz):
                label[i, j, k] = zero if free[i, j, k] else c
    for b in nb.prange(_X_BLOCKS):
        j0, j1 = b * ny // _X_BLOCKS, (b + 1) * ny // _X_BLOCKS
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


@nb.njit(inline="always")
def _touches_blocked(free, i, j, k):
    nx, ny, nz = free.shape
    return ((i > 0 and not free[i - 1, j, k]) or (i < nx - 1 and not free[i + 1, j, k])
            or (j > 0 and not free[i, j - 1, k]) or (j < ny - 1 and not free[i, j + 1, k])
            or (k > 0 and not free[i, j, k - 1]) or (k < nz - 1 and not free[i, j, k + 1]))


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _first_free_mean(h, free):
    """Mean value of the free cells with a blocked 6-neighbour in the grid (the first free
    layer: exactly the free cells next to a cell labelled 1); ``free`` as uint8 (a bool
    mask's ``view(np.uint8)``).

    It reads the mask only, so it runs before the labels and the fill can follow each slab's
    labels (:func:`_layers_fill`). Per-slab partial sums added in slab order, so the mean
    does not depend on the thread count; the rows' interior cells (no grid face next to them)
    are a branch-free loop into elementwise accumulators over k (a scalar float sum cannot be
    vectorized without reassociating it), which add ``h·hit`` with the hit as 0.0 or 1.0:
    the same sum as adding only the hits (0.56 against 0.89 ms at 100³ for a select).
    """
    nx, ny, nz = h.shape
    sums = np.zeros(nx)
    counts = np.zeros(nx)
    one = np.uint8(1)
    for i in nb.prange(nx):
        total = 0.0
        count = 0.0
        acc = np.zeros(nz)
        hits = np.zeros(nz)
        for j in range(ny):
            inner = 0 < i < nx - 1 and 0 < j < ny - 1
            # (inner rows: only their two end cells here, the rest below)
            kstep = nz - 1 if inner and nz > 1 else 1
            for k in range(0, nz, kstep):
                if free[i, j, k] and _touches_blocked(free, i, j, k):
                    total += h[i, j, k]
                    count += 1.0
            if inner and nz > 2:
                fm, fp, jm, jp, row, hr = (free[i - 1, j], free[i + 1, j], free[i, j - 1],
                                           free[i, j + 1], free[i, j], h[i, j])
                for k in range(1, nz - 1):
                    inside = fm[k] & fp[k] & jm[k] & jp[k] & row[k - 1] & row[k + 1]
                    hit = np.float64(row[k] & (inside ^ one))
                    acc[k] += hr[k] * hit
                    hits[k] += hit
        for k in range(nz):
            total += acc[k]
            count += hits[k]
        sums[i] = total
        counts[i] = count
    total = 0.0
    count = 0.0
    for i in range(nx):
        total += sums[i]
        count += counts[i]
    return total / count if count else 0.0


@nb.njit(inline="always")
def _fill_value(hv, lab, slope, layers):
    return hv if lab == 0 else -slope * min(lab, layers)


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _fill(h, label, slope, layers, out):
    nx = h.shape[0]
    n = h.size
    step = n // nx if nx else 0
    hf, lf, of = h.reshape(n), label.reshape(n), out.reshape(n)
    for i in nb.prange(nx):
        for c in range(i * step, (i + 1) * step):
            of[c] = _fill_value(hf[c], lf[c], slope, layers)


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _layers_fill(label, h, layers, slope, out):
    """The y and z label passes of each slab, then its fill while the slab's labels are in
    cache (after :func:`_layers_x`); returns the non-finite count of ``out``. Same values as
    :func:`_layers` and :func:`_fill` in two passes."""
    nx = h.shape[0]
    bads = np.zeros(nx, dtype=np.int64)
    for i in nb.prange(nx):
        _layers_yz(label, i, np.empty(label.shape[2], dtype=np.int16))
        lf, hf, of = label[i].ravel(), h[i].ravel(), out[i].ravel()
        bad = 0
        for c in range(lf.shape[0]):
            v = _fill_value(hf[c], lf[c], slope, layers)
            of[c] = v
            bad += not math.isfinite(v)
        bads[i] = bad
    return bads.sum()


def _check_layers(layers) -> None:
    if int(layers) != layers or not 1 <= layers <= 100:
        raise InvalidParameterError(f"layers must be an integer in [1, 100], got {layers}")


def extend_interior(h: np.ndarray, free: np.ndarray, layers: int = INTERIOR_LAYERS,
                    out: np.ndarray | None = None) -> np.ndarray:
    """h on free cells, ``−min(k, layers)·g`` on the k-th occupied layer (see the module).

    Args:
        h: (nx, ny, nz) Poisson solution, 0 on occupied cells.
        free: (nx, ny, nz) bool, the free cells of that solve.
        layers: Number of graded occupied layers, 1..100.
        out: Optional (nx, ny, nz) C-contiguous float64 array to write into (not ``h``).

    Returns:
        ``out`` (or a new array): equal to ``h`` where ``free``, ≤ 0 elsewhere.

    Raises:
        InvalidParameterError: If ``layers`` is outside 1..100 or ``out`` does not fit.
    """
    _check_layers(layers)
    h = np.ascontiguousarray(h, dtype=np.float64)
    free = np.ascontiguousarray(free, dtype=np.bool_)
    if free.shape != h.shape:
        raise InvalidParameterError(f"free has shape {free.shape}, h has shape {h.shape}")
    if out is None:
        out = np.empty_like(h)
    elif (out.shape != h.shape or out.dtype != np.float64 or not out.flags.c_contiguous
          or not out.flags.writeable or np.shares_memory(out, h)):
        raise InvalidParameterError(
            f"out must be a writeable C-contiguous float64 array of shape {h.shape} that does "
            "not overlap h")
    label = np.empty(h.shape, dtype=np.int16)
    # All cores only while the machine is otherwise idle (see psf_gym.poisson._threads).
    with kernel_threads():
        slope = float(_first_free_mean(h, free.view(np.uint8)))
        _layers(free, int(layers) + 1, label)
        _fill(h, label, max(slope, 0.0), int(layers), out)
    return out


def extend_interior_into(h: np.ndarray, free: np.ndarray, layers: int, out: np.ndarray) -> int:
    """:func:`extend_interior` into ``out``, the labels' last passes and the fill fused slab
    by slab (bitwise the same); returns the number of non-finite values written.

    The producer that :meth:`psf_gym.field.SafetyFunction.advance` takes (bind ``h``,
    ``free`` and ``layers`` first): the field's new samples are written once, in place.

    Args:
        h: (nx, ny, nz) float64 C-contiguous Poisson solution, 0 on occupied cells.
        free: (nx, ny, nz) bool, the free cells of that solve.
        layers: Number of graded occupied layers, 1..100.
        out: (nx, ny, nz) float64 C-contiguous output (not ``h``).
    """
    _check_layers(layers)
    h = np.ascontiguousarray(h, dtype=np.float64)
    free = np.ascontiguousarray(free, dtype=np.bool_)
    for name, a in (("free", free), ("out", out)):
        if a.shape != h.shape:
            raise InvalidParameterError(f"{name} has shape {a.shape}, h has shape {h.shape}")
    label = np.empty(h.shape, dtype=np.int16)
    with kernel_threads():
        slope = max(float(_first_free_mean(h, free.view(np.uint8))), 0.0)
        _layers_x(free, int(layers) + 1, label)
        return int(_layers_fill(label, h, int(layers), slope, out))
