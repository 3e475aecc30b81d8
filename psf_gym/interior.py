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

import numba as nb
import numpy as np

#: Occupied layers [cells] that get a negative value; deeper cells keep the last one.
INTERIOR_LAYERS = 8


@nb.njit(cache=True)
def _layers(free, layers, label):
    """6-connected (city-block) distance of each occupied cell to the free set, capped at
    ``layers + 1``; 0 on free cells. Two raster sweeps give it exactly (the L1 metric is
    separable into the forward and backward half-neighbourhoods)."""
    nx, ny, nz = free.shape
    cap = layers + 1
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if free[i, j, k]:
                    label[i, j, k] = 0
                    continue
                d = cap
                if i > 0:
                    d = min(d, label[i - 1, j, k] + 1)
                if j > 0:
                    d = min(d, label[i, j - 1, k] + 1)
                if k > 0:
                    d = min(d, label[i, j, k - 1] + 1)
                label[i, j, k] = d
    for i in range(nx - 1, -1, -1):
        for j in range(ny - 1, -1, -1):
            for k in range(nz - 1, -1, -1):
                d = label[i, j, k]
                if d == 0:
                    continue
                if i < nx - 1:
                    d = min(d, label[i + 1, j, k] + 1)
                if j < ny - 1:
                    d = min(d, label[i, j + 1, k] + 1)
                if k < nz - 1:
                    d = min(d, label[i, j, k + 1] + 1)
                label[i, j, k] = d


@nb.njit(cache=True)
def _first_free_mean(h, label):
    """Mean value of the free cells with an occupied 6-neighbour (the first free layer)."""
    nx, ny, nz = h.shape
    total = 0.0
    count = 0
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
                    total += h[i, j, k]
                    count += 1
    return total / count if count else 0.0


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
    label = np.empty(h.shape, dtype=np.int16)
    _layers(free, int(layers), label)
    slope = float(_first_free_mean(h, label))
    out = np.empty_like(h)
    _fill(h, label, max(slope, 0.0), int(layers), out)
    return out
