"""Negative extension of a Poisson solution into the buffered obstacles.

The Poisson solve sets h = 0 on every occupied cell, so inside a buffered obstacle the C¹
spline field is flat: h = 0 and ∇h = 0. A sample that ends up there (a moving obstacle
closing in faster than any certified escape, or a start inside the buffer) gives the filter
no direction to recover along, and the CBF row ḣ ≥ −α·h degenerates to 0 ≥ 0.

:func:`extend_interior` replaces the occupied cells' zeros by ``−k·g`` for the k-th layer of
occupied cells (6-connected distance to the free set, capped at ``layers``), g the median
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

import numba as nb
import numpy as np

#: Occupied layers [cells] that get a negative value; deeper cells keep the last one.
INTERIOR_LAYERS = 8
_FAR = 127


@nb.njit(cache=True)
def _layers(free, layers, label):
    """6-connected layer index of each occupied cell (1..layers, or _FAR beyond); 0 if free."""
    nx, ny, nz = free.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                label[i, j, k] = 0 if free[i, j, k] else _FAR
    for layer in range(1, layers + 1):
        for i in range(nx):
            for j in range(ny):
                for k in range(nz):
                    if label[i, j, k] != _FAR:
                        continue
                    prev = layer - 1
                    if ((i > 0 and label[i - 1, j, k] == prev)
                            or (i < nx - 1 and label[i + 1, j, k] == prev)
                            or (j > 0 and label[i, j - 1, k] == prev)
                            or (j < ny - 1 and label[i, j + 1, k] == prev)
                            or (k > 0 and label[i, j, k - 1] == prev)
                            or (k < nz - 1 and label[i, j, k + 1] == prev)):
                        label[i, j, k] = layer


@nb.njit(cache=True)
def _first_free_values(h, label):
    """Values of the free cells with an occupied 6-neighbour (the first free layer)."""
    nx, ny, nz = h.shape
    out = np.empty(nx * ny * nz)
    n = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if label[i, j, k] != 0:
                    continue
                if ((i > 0 and label[i - 1, j, k] == 1) or (i < nx - 1 and label[i + 1, j, k] == 1)
                        or (j > 0 and label[i, j - 1, k] == 1)
                        or (j < ny - 1 and label[i, j + 1, k] == 1)
                        or (k > 0 and label[i, j, k - 1] == 1)
                        or (k < nz - 1 and label[i, j, k + 1] == 1)):
                    out[n] = h[i, j, k]
                    n += 1
    return out[:n]


@nb.njit(cache=True)
def _fill(h, label, slope, layers, out):
    nx, ny, nz = h.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                lab = label[i, j, k]
                if lab == 0:
                    out[i, j, k] = h[i, j, k]
                else:
                    out[i, j, k] = -slope * min(lab, layers)


def extend_interior(h: np.ndarray, free: np.ndarray, layers: int = INTERIOR_LAYERS
                    ) -> np.ndarray:
    """h on free cells, ``−min(k, layers)·g`` on the k-th occupied layer (see the module).

    Args:
        h: (nx, ny, nz) Poisson solution, 0 on occupied cells.
        free: (nx, ny, nz) bool, the free cells of that solve.
        layers: Number of graded occupied layers (≥ 1).

    Returns:
        A new (nx, ny, nz) float64 array; equal to ``h`` where ``free``, ≤ 0 elsewhere.
    """
    h = np.ascontiguousarray(h, dtype=np.float64)
    free = np.ascontiguousarray(free, dtype=np.bool_)
    label = np.empty(h.shape, dtype=np.int8)
    _layers(free, int(layers), label)
    first = _first_free_values(h, label)
    slope = float(np.median(first)) if first.size else 0.0
    out = np.empty_like(h)
    _fill(h, label, max(slope, 0.0), int(layers), out)
    return out
