"""Numba kernels of the 7-point Poisson stencil on padded, masked voxel arrays.

Every array here is *padded*: shape ``(n0 + 2, n1 + 2, n2 + 2)`` with a ring of ghost cells
that stays 0, so the stencil never needs a bounds check and the Dirichlet condition outside the
grid is the ghost value. ``m`` is a ``uint8`` mask (1 = free, unknown; 0 = Dirichlet 0, incl. the
ghost ring). The discrete equation on a free cell of spacing ``s`` is

    (sum of the 6 neighbours - 6 x) / s**2 = b,

so a Gauss-Seidel update is ``x = (sum6 - s**2 b) / 6``. The right-hand side is either an array
``b`` or, when ``const`` is True, the scalar ``bc`` (the array is then a dummy), which saves a
full memory stream on the finest level where the forcing is usually constant.

Each kernel exists as a parallel (``prange`` over the first axis) and a serial variant; the
serial one is used on coarse levels where thread start-up costs more than the work.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_SIXTH = 1.0 / 6.0


@njit(inline="always", fastmath=False)
def _relax_plane(x, m, b, bc, const, dg, dconst, s2, omega, i, color):
    # Per row: the Gauss-Seidel value of every cell into a row buffer (a contiguous loop, one
    # variant per rhs/diagonal kind so that each vectorizes), then one contiguous blend that
    # moves only this colour's free cells (factor omega * m * pattern; 1.0 x omega is exact,
    # so the updated cells get bitwise the old stride-2 result). Twice the arithmetic of a
    # stride-2 loop, but SIMD instead of scalar.
    n1 = x.shape[1] - 1
    n2 = x.shape[2] - 1
    # Buffers in x's type: float32 coarse levels then relax in float32 SIMD (8 lanes).
    g = np.empty_like(x[i, 0])
    pat = np.zeros_like(x[i, :2])
    for k in range(1, n2):
        pat[k & 1, k] = 1.0  # pat[p, k] = 1 where k has parity p
    srhs = s2 * bc
    for j in range(1, n1):
        cw = pat[(color + i + j) & 1]  # colour cells: padded k = color + i + j (mod 2)
        if const and dconst:
            for k in range(1, n2):
                g[k] = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                        + x[i, j, k - 1] + x[i, j, k + 1] - srhs) * _SIXTH
        elif const:
            for k in range(1, n2):
                g[k] = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                        + x[i, j, k - 1] + x[i, j, k + 1] - srhs) * dg[i, j, k]
        elif dconst:
            for k in range(1, n2):
                g[k] = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                        + x[i, j, k - 1] + x[i, j, k + 1] - s2 * b[i, j, k]) * _SIXTH
        else:
            for k in range(1, n2):
                g[k] = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                        + x[i, j, k - 1] + x[i, j, k + 1] - s2 * b[i, j, k]) * dg[i, j, k]
        for k in range(1, n2):
            v = x[i, j, k]
            x[i, j, k] = v + (omega * m[i, j, k] * cw[k]) * (g[k] - v)


@njit(parallel=True, cache=True, fastmath=False)
def rb_sweep_par(x, m, b, bc, const, dg, dconst, s2, omega):
    """One red-black (S)GS/SOR sweep in place: red cells ((i+j+k) even) first, then black.

    Args:
        x: (n0+2, n1+2, n2+2) float64 iterate, updated in place.
        m: uint8 mask of the same shape (1 = free).
        b: Right-hand side array (same shape) unless ``const``.
        bc: Constant right-hand side, used when ``const``.
        const: Whether the right-hand side is the scalar ``bc``.
        dg: *Inverse* diagonal coefficients (coarse levels, see ``hierarchy``) unless
            ``dconst``: a multiply, not a divide, per cell.
        dconst: Whether the diagonal is the plain 7-point 6 (finest level).
        s2: Squared spacing [m^2].
        omega: Relaxation factor (1 = Gauss-Seidel).
    """
    n0 = x.shape[0] - 2
    for color in range(2):
        for i in prange(1, n0 + 1):
            _relax_plane(x, m, b, bc, const, dg, dconst, s2, omega, i, color)


@njit(cache=True, fastmath=False)
def rb_sweep_ser(x, m, b, bc, const, dg, dconst, s2, omega):
    """Serial twin of :func:`rb_sweep_par`."""
    # Wavefront order: black cells of plane i - 1 only depend on red cells of planes i - 2..i,
    # so relaxing red(i) then black(i - 1) is the same sweep in one pass through memory.
    n0 = x.shape[0] - 2
    for i in range(1, n0 + 1):
        _relax_plane(x, m, b, bc, const, dg, dconst, s2, omega, i, 0)
        if i > 1:
            _relax_plane(x, m, b, bc, const, dg, dconst, s2, omega, i - 1, 1)
    _relax_plane(x, m, b, bc, const, dg, dconst, s2, omega, n0, 1)


@njit(cache=True, fastmath=False)
def rb_sweeps_ser(x, m, b, bc, const, dg, dconst, s2, omega, sweeps):
    """``sweeps`` calls of :func:`rb_sweep_ser` in one dispatch (small levels)."""
    for _ in range(sweeps):
        rb_sweep_ser(x, m, b, bc, const, dg, dconst, s2, omega)


@njit(inline="always", fastmath=False)
def _residual_at(x, b, bc, const, dg, dconst, inv_s2, i, j, k):
    rhs = bc if const else b[i, j, k]
    diag = 6.0 if dconst else dg[i, j, k]
    lap = (
        x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
        + x[i, j, k - 1] + x[i, j, k + 1] - diag * x[i, j, k]
    ) * inv_s2
    return rhs - lap


@njit(inline="always", fastmath=False)
def _residual_row(x, m, b, bc, const, dg, dconst, inv_s2, i, j, out):
    # Masked residual of one fine row into out[1:n2+1]. The four (rhs, diagonal) variants are
    # separate branch-free loops so that each one vectorizes.
    n = x.shape[2] - 1
    if dconst and const:
        for k in range(1, n):
            lap = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                   + x[i, j, k - 1] + x[i, j, k + 1] - 6.0 * x[i, j, k]) * inv_s2
            out[k] = m[i, j, k] * (bc - lap)
    elif dconst:
        for k in range(1, n):
            lap = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                   + x[i, j, k - 1] + x[i, j, k + 1] - 6.0 * x[i, j, k]) * inv_s2
            out[k] = m[i, j, k] * (b[i, j, k] - lap)
    else:
        for k in range(1, n):
            lap = (x[i - 1, j, k] + x[i + 1, j, k] + x[i, j - 1, k] + x[i, j + 1, k]
                   + x[i, j, k - 1] + x[i, j, k + 1] - dg[i, j, k] * x[i, j, k]) * inv_s2
            out[k] = m[i, j, k] * (b[i, j, k] - lap)


@njit(inline="always", fastmath=False)
def _restrict_plane(x, m, b, bc, const, dg, dconst, inv_s2, rc, mc, ci):
    # Fused residual + 8-child mean for coarse plane ci: the fine residual is never stored.
    # Rows past an odd-sized fine grid stay 0 in the row buffers (absent = blocked).
    nf0 = x.shape[0] - 2
    nf1 = x.shape[1] - 2
    row = np.zeros(x.shape[2] + 1)
    pair = np.zeros(x.shape[2] + 1)
    # Elementwise squares, summed once per plane: a scalar running sum is a serial chain
    # (and numba-level inlining drops a callee's fastmath flags, so it cannot be reassociated).
    sq = np.zeros(x.shape[2] + 1)
    for cj in range(1, rc.shape[1] - 1):
        pair[:] = 0.0
        for di in range(2):
            i = 2 * ci - 1 + di
            if i > nf0:
                continue
            for dj in range(2):
                j = 2 * cj - 1 + dj
                if j > nf1:
                    continue
                _residual_row(x, m, b, bc, const, dg, dconst, inv_s2, i, j, row)
                for k in range(1, x.shape[2] - 1):
                    pair[k] += row[k]
                    sq[k] += row[k] * row[k]
        for ck in range(1, rc.shape[2] - 1):
            rc[ci, cj, ck] = 0.125 * (pair[2 * ck - 1] + pair[2 * ck])
    acc = 0.0
    for k in range(sq.shape[0]):
        acc += sq[k]
    return acc


@njit(parallel=True, cache=True, fastmath=False)
def residual_restrict_par(x, m, b, bc, const, dg, dconst, inv_s2, rc, mc):
    """Restrict the residual ``b - A x`` to the coarse right-hand side ``rc`` (8-child mean).

    Fine cells beyond an odd-sized grid (the last coarse layer has one child layer) count as
    non-free. Blocked coarse cells get their children's mean too: :func:`fold_blocked` then
    hands it to their free neighbours (``mc`` is accepted for a uniform signature).

    Returns:
        The squared 2-norm of the fine residual over the free fine cells.
    """
    acc = 0.0
    for ci in prange(1, rc.shape[0] - 1):
        acc += _restrict_plane(x, m, b, bc, const, dg, dconst, inv_s2, rc, mc, ci)
    return acc


@njit(cache=True, fastmath=False)
def residual_restrict_ser(x, m, b, bc, const, dg, dconst, inv_s2, rc, mc):
    """Serial twin of :func:`residual_restrict_par`."""
    acc = 0.0
    for ci in range(1, rc.shape[0] - 1):
        acc += _restrict_plane(x, m, b, bc, const, dg, dconst, inv_s2, rc, mc, ci)
    return acc


@njit(inline="always", fastmath=False)
def _prolong_plane(x, m, ec, i):
    # Cell-centred trilinear interpolation: weights 3/4 (own parent) and 1/4 (next parent on
    # the child's side) per axis. The (i, j) blend of four coarse rows is formed once per fine
    # row, then the k blend is two stride-2 passes.
    # (Weights and blend in x's type, as in ``_split._prolong_plane``.)
    ci = (i + 1) // 2
    ni = ci - 1 if (i & 1) else ci + 1
    nc2 = ec.shape[2]
    row = np.empty(nc2, dtype=x.dtype)
    w3 = x.dtype.type(0.75)
    w1 = x.dtype.type(0.25)
    n2 = x.shape[2] - 2
    for j in range(1, x.shape[1] - 1):
        cj = (j + 1) // 2
        nj = cj - 1 if (j & 1) else cj + 1
        for q in range(nc2):
            row[q] = w3 * (w3 * ec[ci, cj, q] + w1 * ec[ci, nj, q]) + w1 * (
                w3 * ec[ni, cj, q] + w1 * ec[ni, nj, q]
            )
        for q in range(1, nc2 - 1):
            k = 2 * q - 1  # odd padded k: lower child, neighbour parent q - 1
            x[i, j, k] += m[i, j, k] * (w3 * row[q] + w1 * row[q - 1])
            k += 1
            if k <= n2:
                x[i, j, k] += m[i, j, k] * (w3 * row[q] + w1 * row[q + 1])


@njit(parallel=True, cache=True, fastmath=False)
def prolong_add_par(x, m, ec):
    """``x += P ec`` on free fine cells (trilinear, cell-centred)."""
    for i in prange(1, x.shape[0] - 1):
        _prolong_plane(x, m, ec, i)


@njit(cache=True, fastmath=False)
def prolong_add_ser(x, m, ec):
    """Serial twin of :func:`prolong_add_par`."""
    for i in range(1, x.shape[0] - 1):
        _prolong_plane(x, m, ec, i)


@njit(parallel=True, cache=True, fastmath=False)
def residual_norm2(x, m, b, bc, const, dg, dconst, inv_s2):
    """Squared 2-norm of ``b - A x`` over the free cells."""
    acc = 0.0
    for i in prange(1, x.shape[0] - 1):
        for j in range(1, x.shape[1] - 1):
            for k in range(1, x.shape[2] - 1):
                if m[i, j, k]:
                    r = _residual_at(x, b, bc, const, dg, dconst, inv_s2, i, j, k)
                    acc += r * r
    return acc


def load_padded(dst, src, m):
    """``dst[1:-1, 1:-1, 1:-1] = src`` with non-free cells zeroed.

    Returns:
        Number of non-finite entries of ``src`` (anywhere; they are stored as 0).
    """
    from psf_gym.poisson._warm import load_clamped

    return load_clamped(dst, src, m, -np.inf)


@njit(parallel=True, cache=True, fastmath=False)
def store_interior(dst, src):
    """``dst = src[1:-1, 1:-1, 1:-1]`` (parallel copy out of the padded array)."""
    for i in prange(dst.shape[0]):
        for j in range(dst.shape[1]):
            for k in range(dst.shape[2]):
                dst[i, j, k] = src[i + 1, j + 1, k + 1]


@njit(parallel=True, cache=True, fastmath=False)
def load_mask(dst, free):
    """``dst[1:-1, 1:-1, 1:-1] = free`` as uint8; returns the number of free cells."""
    count = 0
    for i in prange(free.shape[0]):
        for j in range(free.shape[1]):
            for k in range(free.shape[2]):
                f = free[i, j, k]
                dst[i + 1, j + 1, k + 1] = 1 if f else 0
                count += 1 if f else 0
    return count


def dummy_rhs() -> np.ndarray:
    """A (1, 1, 1) placeholder passed as ``b`` (or ``dg``) when that operand is constant."""
    return np.zeros((1, 1, 1))
