"""Local relaxation of a warm start around the cells whose free/blocked state changed.

When obstacles move, the previous solution is wrong mostly in a thin shell: newly freed cells
hold 0 next to positive neighbours, and the neighbours of newly blocked cells lose support. One
Gauss-Seidel pass over the 3x3x3 blocks around those cells costs ~1% of a sweep per changed
cell and removes most of that large, local residual (on the benchmark it drops from ~2 to ~0.4
relative, as much as a whole V-cycle does), so the cycles only have the smooth part left.

The remaining kernels serve the windowed update of :mod:`psf_gym.poisson.local` (constant
forcing, finest level, padded arrays as in :mod:`._stencil`).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, fastmath=False)
def find_changed(src, m, idx):
    """Cells whose state changed between ``src`` (previous h) and the mask ``m``.

    A free cell with ``src <= 0`` was blocked before; a blocked cell with ``src > 0`` was free
    (a PSF is positive on its free cells; its occupied ones hold 0, or negative values after
    the interior extension of :mod:`psf_gym.interior`, as the pipeline's warm starts do).

    Args:
        src: (n0, n1, n2) previous solution.
        m: Padded uint8 mask of the new free set.
        idx: (cap, 3) int64 output of padded indices.

    Returns:
        Number of changed cells (may exceed ``cap``; then only ``cap`` are stored).
    """
    count = 0
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            for k in range(src.shape[2]):
                free = m[i + 1, j + 1, k + 1] != 0
                if free == (src[i, j, k] <= 0.0):
                    if count < idx.shape[0]:
                        idx[count, 0] = i + 1
                        idx[count, 1] = j + 1
                        idx[count, 2] = k + 1
                    count += 1
    return count


@njit(cache=True, fastmath=False)
def relax_around(x, m, b, bc, const, s2, idx, count):
    """One Gauss-Seidel pass over the free cells of the 3x3x3 block around each changed cell."""
    for c in range(count):
        i0, j0, k0 = idx[c, 0], idx[c, 1], idx[c, 2]
        for i in range(max(1, i0 - 1), min(x.shape[0] - 1, i0 + 2)):
            for j in range(max(1, j0 - 1), min(x.shape[1] - 1, j0 + 2)):
                for k in range(max(1, k0 - 1), min(x.shape[2] - 1, k0 + 2)):
                    if m[i, j, k]:
                        rhs = bc if const else b[i, j, k]
                        x[i, j, k] = (
                            x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                            + x[i, j, k - 1] + x[i, j, k + 1] - s2 * rhs
                        ) / 6.0


@njit(cache=True, fastmath=False)
def diff_mask(new, old, idx):
    """Cells where the bool masks ``new`` and ``old`` (same (n0, n1, n2) shape) differ.

    Returns:
        Number of differing cells; the first ``len(idx)`` are stored in ``idx`` (cap, 3) as
        unpadded indices.
    """
    count = 0
    for i in range(new.shape[0]):
        for j in range(new.shape[1]):
            for k in range(new.shape[2]):
                if new[i, j, k] != old[i, j, k]:
                    if count < idx.shape[0]:
                        idx[count, 0] = i
                        idx[count, 1] = j
                        idx[count, 2] = k
                    count += 1
    return count


@njit(cache=True, fastmath=False)
def patch_mask(m, new, idx, count):
    """``m[c + 1] = new[c]`` for the ``count`` changed cells ``c`` of ``idx`` (padded mask)."""
    for c in range(count):
        i, j, k = idx[c, 0], idx[c, 1], idx[c, 2]
        m[i + 1, j + 1, k + 1] = 1 if new[i, j, k] else 0


@njit(cache=True, fastmath=False)
def window_residual(x, m, bc, inv_s2, i0, j0, k0, out):
    """Residual ``bc - A x`` of the window starting at unpadded cell (i0, j0, k0).

    ``out`` (w0, w1, w2) receives it (0 on blocked cells); cells outside the window enter as
    fixed Dirichlet data. Returns the squared norm over the window.
    """
    acc = 0.0
    for a in range(out.shape[0]):
        i = i0 + 1 + a
        for b in range(out.shape[1]):
            j = j0 + 1 + b
            for c in range(out.shape[2]):
                k = k0 + 1 + c
                lap = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                       + x[i, j, k - 1] + x[i, j, k + 1] - 6.0 * x[i, j, k]) * inv_s2
                r = m[i, j, k] * (bc - lap)
                out[a, b, c] = r
                acc += r * r
    return acc


@njit(cache=True, fastmath=False)
def add_window(x, delta, i0, j0, k0, lo):
    """``x[window] = max(x[window] + delta, lo)`` (delta is 0 on blocked cells, which hold 0)."""
    for a in range(delta.shape[0]):
        for b in range(delta.shape[1]):
            for c in range(delta.shape[2]):
                v = x[i0 + 1 + a, j0 + 1 + b, k0 + 1 + c] + delta[a, b, c]
                x[i0 + 1 + a, j0 + 1 + b, k0 + 1 + c] = v if v > lo else lo


@njit(parallel=True, cache=True, fastmath=False)
def load_clamped(dst, src, m, lo):
    """``dst[1:-1, 1:-1, 1:-1] = max(src, lo)`` on free cells, 0 elsewhere.

    Returns:
        Number of non-finite entries of ``src`` (stored as 0).
    """
    bad = 0
    for i in prange(src.shape[0]):
        for j in range(src.shape[1]):
            for k in range(src.shape[2]):
                v = src[i, j, k]
                if not np.isfinite(v):
                    bad += 1
                    v = 0.0
                v = v if v > lo else lo
                dst[i + 1, j + 1, k + 1] = v if m[i + 1, j + 1, k + 1] else 0.0
    return bad


@njit(parallel=True, cache=True, fastmath=False)
def residual_store(x, m, bc, inv_s2, h, lo, out):
    """``h = max(x[1:-1, 1:-1, 1:-1], lo)`` fused with the residual norm of the unclamped x.

    Returns:
        Squared residual norm over the free cells; ``out[0]`` = number of clamped cells (when
        > 0 the norm is not that of h and the caller recomputes it).
    """
    acc = 0.0
    clamped = 0
    for i in prange(h.shape[0]):
        for j in range(h.shape[1]):
            for k in range(h.shape[2]):
                p, q, s = i + 1, j + 1, k + 1
                v = x[p, q, s]
                if v < lo:
                    clamped += 1
                    v = lo
                h[i, j, k] = v
                lap = (x[p - 1, q, s] + x[p + 1, q, s] + x[p, q - 1, s] + x[p, q + 1, s]
                       + x[p, q, s - 1] + x[p, q, s + 1] - 6.0 * x[p, q, s]) * inv_s2
                r = m[p, q, s] * (bc - lap)
                acc += r * r
    out[0] = clamped
    return acc


@njit(cache=True, fastmath=False)
def restrict_box(x, m, bc, inv_s2, rc, c0, c1):
    """Restricted residual (8-child mean, as in ``_stencil``) on the coarse cells [c0, c1).

    Args:
        x, m: Fine padded iterate and mask.
        bc: Constant right-hand side.
        inv_s2: 1 / fine spacing^2 [1/m^2].
        rc: Coarse padded right-hand side (written on the range only).
        c0, c1: (3,) int padded coarse index ranges (half-open, inside the interior).
    """
    nf0, nf1, nf2 = x.shape[0] - 2, x.shape[1] - 2, x.shape[2] - 2
    for ci in range(c0[0], c1[0]):
        for cj in range(c0[1], c1[1]):
            for ck in range(c0[2], c1[2]):
                acc = 0.0
                for di in range(2):
                    i = 2 * ci - 1 + di
                    for dj in range(2):
                        j = 2 * cj - 1 + dj
                        for dk in range(2):
                            k = 2 * ck - 1 + dk
                            if i <= nf0 and j <= nf1 and k <= nf2 and m[i, j, k]:
                                lap = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k]
                                       + x[i, j + 1, k] + x[i, j, k - 1] + x[i, j, k + 1]
                                       - 6.0 * x[i, j, k]) * inv_s2
                                acc += bc - lap
                rc[ci, cj, ck] = 0.125 * acc
