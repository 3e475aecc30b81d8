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
from psf_gym.first_free import _ordered_mean, _slab_sums, _touches_blocked
from psf_gym.layer_labels import LayerLabels, _layers, _layers_x, _layers_yz
from psf_gym.poisson._threads import kernel_threads

#: Occupied layers [cells] that get a negative value; deeper cells keep the last one.
INTERIOR_LAYERS = 8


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
        sums[i], counts[i] = _slab_sums(total, count, acc, hits)
    return _ordered_mean(sums, counts)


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


@nb.njit(inline="always")
def _fill_slab(h, label, slope, layers, out, i):
    # The fill of slab i; returns its non-finite count.
    lf, hf, of = label[i].ravel(), h[i].ravel(), out[i].ravel()
    bad = 0
    for c in range(lf.shape[0]):
        v = _fill_value(hf[c], lf[c], slope, layers)
        of[c] = v
        bad += not math.isfinite(v)
    return bad


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _fill_counting(h, label, slope, layers, out):
    """:func:`_fill` from complete labels; returns the non-finite count of ``out``."""
    nx = h.shape[0]
    bads = np.zeros(nx, dtype=np.int64)
    for i in nb.prange(nx):
        bads[i] = _fill_slab(h, label, slope, layers, out, i)
    return bads.sum()


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _fill_blocked(h, label, slope, layers):
    """:func:`_fill` in place: only the occupied cells (label >= 1) of ``h`` are written,
    with the same values; the free cells keep theirs (the labels are read, h is not).

    A row without a free cell (the slabs a buffered workspace face blocks: ~40% of the
    moving scene's grid) is one branch-free SIMD loop; the others store cell by cell.
    """
    nx, ny, nz = h.shape
    for i in nb.prange(nx):
        for j in range(ny):
            lab, row = label[i, j], h[i, j]
            low = lab[0]
            for k in range(1, nz):
                low = min(low, lab[k])
            if low != 0:
                for k in range(nz):
                    row[k] = -slope * min(lab[k], layers)
            else:
                for k in range(nz):
                    if lab[k] != 0:
                        row[k] = -slope * min(lab[k], layers)


@nb.njit(parallel=True, cache=True, boundscheck=False)
def _layers_fill(label, h, layers, slope, out):
    """The y and z label passes of each slab, then its fill while the slab's labels are in
    cache (after :func:`~psf_gym.layer_labels._layers_x`); returns the non-finite count of
    ``out``. Same values as :func:`~psf_gym.layer_labels._layers` and :func:`_fill` in two
    passes."""
    nx = h.shape[0]
    bads = np.zeros(nx, dtype=np.int64)
    for i in nb.prange(nx):
        _layers_yz(label, i, np.empty(label.shape[2], dtype=np.int16))
        bads[i] = _fill_slab(h, label, slope, layers, out, i)
    return bads.sum()


def _check_layers(layers) -> None:
    if int(layers) != layers or not 1 <= layers <= 100:
        raise InvalidParameterError(f"layers must be an integer in [1, 100], got {layers}")


def extend_interior(h: np.ndarray, free: np.ndarray, layers: int = INTERIOR_LAYERS,
                    out: np.ndarray | None = None,
                    labels: LayerLabels | None = None) -> np.ndarray:
    """h on free cells, ``−min(k, layers)·g`` on the k-th occupied layer (see the module).

    Args:
        h: (nx, ny, nz) Poisson solution, 0 on occupied cells.
        free: (nx, ny, nz) bool, the free cells of that solve.
        layers: Number of graded occupied layers, 1..100.
        out: Optional (nx, ny, nz) C-contiguous float64 array to write into (not ``h``).
        labels: Optional :class:`~psf_gym.layer_labels.LayerLabels` of the previous masks:
            the labels are then updated around the cells where ``free`` changed (same
            values) and kept for the next call.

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
    # All cores only while the machine is otherwise idle (see psf_gym.poisson._threads).
    with kernel_threads():
        if labels is None:
            slope = float(_first_free_mean(h, free.view(np.uint8)))
            label = np.empty(h.shape, dtype=np.int16)
            _layers(free, int(layers) + 1, label)
        else:
            label = labels.labels(free, int(layers) + 1)
            slope = labels.first_free_mean(h)  # (the same bits, from the kept layer lists)
        _fill(h, label, max(slope, 0.0), int(layers), out)
    return out


def extend_interior_into(h: np.ndarray, free: np.ndarray, layers: int, out: np.ndarray,
                         labels: LayerLabels | None = None) -> int:
    """:func:`extend_interior` into ``out`` (bitwise the same); returns the number of
    non-finite values written. Without ``labels`` the labels' last passes and the fill run
    fused slab by slab; with them (:class:`~psf_gym.layer_labels.LayerLabels`, as in
    :func:`extend_interior`) only the labels around the changed cells are recomputed and the
    fill is one pass.

    The producer that :meth:`psf_gym.field.SafetyFunction.advance` takes (bind ``h``,
    ``free`` and ``layers`` first): the field's new samples are written once, in place.

    Args:
        h: (nx, ny, nz) float64 C-contiguous Poisson solution, 0 on occupied cells.
        free: (nx, ny, nz) bool, the free cells of that solve.
        layers: Number of graded occupied layers, 1..100.
        out: (nx, ny, nz) float64 C-contiguous output (not ``h``).
        labels: Optional :class:`~psf_gym.layer_labels.LayerLabels` of the previous masks.
    """
    _check_layers(layers)
    h = np.ascontiguousarray(h, dtype=np.float64)
    free = np.ascontiguousarray(free, dtype=np.bool_)
    for name, a in (("free", free), ("out", out)):
        if a.shape != h.shape:
            raise InvalidParameterError(f"{name} has shape {a.shape}, h has shape {h.shape}")
    with kernel_threads():
        if labels is not None:
            label = labels.labels(free, int(layers) + 1)
            slope = max(labels.first_free_mean(h), 0.0)
            return int(_fill_counting(h, label, slope, int(layers), out))
        slope = max(float(_first_free_mean(h, free.view(np.uint8))), 0.0)
        label = np.empty(h.shape, dtype=np.int16)
        _layers_x(free, int(layers) + 1, label)
        return int(_layers_fill(label, h, int(layers), slope, out))


def extend_interior_in_place(h: np.ndarray, free: np.ndarray, layers: int,
                             labels: LayerLabels) -> int:
    """:func:`extend_interior` written over ``h`` itself: its occupied cells get the graded
    negative values, its free cells stay (bitwise the field :func:`extend_interior_into`
    writes, without a pass that reads and copies every cell). Returns 0, the number of
    non-finite values written (the slope is finite; ``h``'s free cells are the solver's,
    which never returns a non-finite value), so that it serves as a producer of
    :meth:`psf_gym.field.SafetyFunction.advance` with ``out=h``.

    Args:
        h: (nx, ny, nz) float64 C-contiguous, writeable Poisson solution, 0 on occupied cells
            (e.g. a fresh :class:`~psf_gym.poisson.PoissonResult`'s ``h``, which then no
            longer is 0 there).
        free: (nx, ny, nz) bool, the free cells of that solve.
        layers: Number of graded occupied layers, 1..100.
        labels: :class:`~psf_gym.layer_labels.LayerLabels` of the previous masks.
    """
    _check_layers(layers)
    free = np.ascontiguousarray(free, dtype=np.bool_)
    if (free.shape != h.shape or h.dtype != np.float64 or not h.flags.c_contiguous
            or not h.flags.writeable):
        raise InvalidParameterError(
            f"h must be a writeable C-contiguous float64 array of free's shape {free.shape}, "
            f"got {h.dtype} {h.shape}")
    with kernel_threads():
        label = labels.labels(free, int(layers) + 1)
        slope = max(labels.first_free_mean(h), 0.0)
        _fill_blocked(h, label, slope, int(layers))
    return 0
