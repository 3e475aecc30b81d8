"""Finest multigrid level in a red-black split layout: every kernel is a contiguous SIMD loop.

In the natural layout a red-black sweep touches every other cell of a row (stride 2), which
does not vectorize: the old kernel ran at ~4 ns/cell, compute-bound. Here each grid row is split
by the parity of its unpadded index ``k``:

* ``E[i, j, q]`` holds ``k = 2q`` (q = 0 .. h-1, h = ceil(n2 / 2)); ``E[i, j, h]`` is a ghost;
* ``O[i, j, p]`` holds ``k = 2p - 1`` (p = 1 .. floor(n2 / 2)); ``O[i, j, 0]`` (k = -1) and, for
  odd n2, ``O[i, j, h]`` (k = n2) are ghosts.

Both are stacked in one ``(2, n0 + 2, n1 + 2, h + 1)`` array (i, j padded as in ``_stencil``).
The i/j neighbours of ``E[i, j, q]`` are ``E[i +- 1, j, q]``, ``E[i, j +- 1, q]`` (same array,
same q) and its k neighbours are ``O[i, j, q]`` and ``O[i, j, q + 1]``; symmetrically ``O[i, j, p]``
sees ``E[i, j, p - 1]`` and ``E[i, j, p]``. One colour of a row is exactly one of its two halves,
so a half sweep relaxes one contiguous half-row per row (in place, no read-after-write
hazard), the residual/restriction pairs ``E[q]`` with ``O[q + 1]`` (the two k-children of coarse
cell q) and the prolongation writes whole half-rows. The arithmetic per cell is the same as in
``_stencil`` (same colour order, same formulas), only the loops differ. The same kernels run on
float32 storage (the mixed-precision solver, :mod:`.mixed`): the scalars ``c6`` (= 6) and
``c16`` (= 1/6) and those that :class:`~.split_level.SplitFine` passes come in the storage type,
so a float32 level does float32 SIMD arithmetic (8 lanes) and a float64 one is bitwise as
before; only the squared-norm and restriction accumulators are always float64.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


def split_shape(shape: tuple[int, int, int]) -> tuple[int, int, int, int]:
    """Storage shape ``(2, n0 + 2, n1 + 2, h + 1)`` of a split array for interior ``shape``."""
    n0, n1, n2 = shape
    return (2, n0 + 2, n1 + 2, (n2 + 1) // 2 + 1)


@njit(inline="always", fastmath=False)
def _relax_row(x, m, b, bc, const, s2, omega, c16, i, j, par):
    # par = 0: relax the E half of row (i, j); par = 1: the O half (see module docstring).
    # Separate loops for constant / array right-hand sides: a select in the loop blocks SIMD.
    src = 1 - par
    lo = par
    hi = x.shape[3] - 1 + par
    if const:
        srhs = s2 * bc
        for q in range(lo, hi):
            g = (x[par, i - 1, j, q] + x[par, i + 1, j, q] + x[par, i, j - 1, q]
                 + x[par, i, j + 1, q] + x[src, i, j, q - par] + x[src, i, j, q + 1 - par]
                 - srhs) * c16
            v = x[par, i, j, q]
            x[par, i, j, q] = v + (omega * m[par, i, j, q]) * (g - v)
    else:
        for q in range(lo, hi):
            g = (x[par, i - 1, j, q] + x[par, i + 1, j, q] + x[par, i, j - 1, q]
                 + x[par, i, j + 1, q] + x[src, i, j, q - par] + x[src, i, j, q + 1 - par]
                 - s2 * b[par, i, j, q]) * c16
            v = x[par, i, j, q]
            x[par, i, j, q] = v + (omega * m[par, i, j, q]) * (g - v)


@njit(inline="always", fastmath=False)
def _relax_plane(x, m, b, bc, const, s2, omega, c16, i, color):
    # Colour c relaxes padded k = c + i + j (mod 2); E holds odd padded k, O even ones.
    for j in range(1, x.shape[2] - 1):
        par = 1 - ((color + i + j) & 1)
        _relax_row(x, m, b, bc, const, s2, omega, c16, i, j, par)


@njit(parallel=True, cache=True, fastmath=False)
def sweep_par(x, m, b, bc, const, s2, omega, c16):
    """One red-black SOR sweep in place (red, then black), planes in parallel.

    Args:
        x: (2, n0+2, n1+2, h+1) float64 split iterate.
        m: Same-shape uint8 mask (1 = free, 0 = blocked or ghost).
        b: Split right-hand side unless ``const`` (then a dummy).
        bc: Constant right-hand side used when ``const``.
        const: Whether the right-hand side is ``bc``.
        s2: Squared spacing [m^2].
        omega: Relaxation factor in (0, 2).
        c16: 1/6 in the storage type.
    """
    n0 = x.shape[1] - 2
    for color in range(2):
        for i in prange(1, n0 + 1):
            _relax_plane(x, m, b, bc, const, s2, omega, c16, i, color)


@njit(cache=True, fastmath=False)
def sweep_ser(x, m, b, bc, const, s2, omega, c16, sweeps):
    """``sweeps`` serial sweeps of :func:`sweep_par`, fused into one pass through memory.

    Wavefront order: half sweep h (0 = red of sweep 1, 1 = black of sweep 1, ...) relaxes
    plane ``i - h`` when the front is at ``i``. Plane ``i - h`` then only reads planes the
    previous half sweep has finished, so this is exactly ``sweeps`` sequential sweeps while the
    working set (2 * sweeps + 1 planes) stays in L2: the sweeps are memory-bound, so fusing
    two costs about as much as one.
    """
    n0 = x.shape[1] - 2
    halves = 2 * sweeps
    for i in range(1, n0 + halves):
        for hs in range(halves):
            ip = i - hs
            if 1 <= ip <= n0:
                _relax_plane(x, m, b, bc, const, s2, omega, c16, ip, hs & 1)


@njit(inline="always", fastmath=False)
def _accumulate_rows(x, m, b, bc, const, inv_s2, c6, i, j, pair, sq):
    # pair[q] += residual of E[q] + residual of O[q + 1] (the k-children of coarse unpadded
    # cell q); sq[q] += their squares. Elementwise accumulators keep the loop vectorizable
    # without reassociating any sum. Blocked and ghost cells contribute 0. The constant and
    # array right-hand sides are separate loops: a select inside one loop blocks SIMD.
    if const:
        for q in range(x.shape[3] - 1):
            p = q + 1
            lap_e = (x[0, i - 1, j, q] + x[0, i + 1, j, q] + x[0, i, j - 1, q]
                     + x[0, i, j + 1, q] + x[1, i, j, q] + x[1, i, j, p]
                     - c6 * x[0, i, j, q]) * inv_s2
            lap_o = (x[1, i - 1, j, p] + x[1, i + 1, j, p] + x[1, i, j - 1, p]
                     + x[1, i, j + 1, p] + x[0, i, j, q] + x[0, i, j, p]
                     - c6 * x[1, i, j, p]) * inv_s2
            re = m[0, i, j, q] * (bc - lap_e)
            ro = m[1, i, j, p] * (bc - lap_o)
            pair[q] += re + ro
            sq[q] += re * re + ro * ro
    else:
        for q in range(x.shape[3] - 1):
            p = q + 1
            lap_e = (x[0, i - 1, j, q] + x[0, i + 1, j, q] + x[0, i, j - 1, q]
                     + x[0, i, j + 1, q] + x[1, i, j, q] + x[1, i, j, p]
                     - c6 * x[0, i, j, q]) * inv_s2
            lap_o = (x[1, i - 1, j, p] + x[1, i + 1, j, p] + x[1, i, j - 1, p]
                     + x[1, i, j + 1, p] + x[0, i, j, q] + x[0, i, j, p]
                     - c6 * x[1, i, j, p]) * inv_s2
            re = m[0, i, j, q] * (b[0, i, j, q] - lap_e)
            ro = m[1, i, j, p] * (b[1, i, j, p] - lap_o)
            pair[q] += re + ro
            sq[q] += re * re + ro * ro


@njit(inline="always", fastmath=False)
def _restrict_plane(x, m, b, bc, const, inv_s2, c6, rc, ci):
    nf0 = x.shape[1] - 2
    nf1 = x.shape[2] - 2
    nh = x.shape[3] - 1
    pair = np.empty(nh)
    sq = np.zeros(nh)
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
                _accumulate_rows(x, m, b, bc, const, inv_s2, c6, i, j, pair, sq)
        for q in range(nh):
            rc[ci, cj, q + 1] = 0.125 * pair[q]
    acc = 0.0
    for q in range(nh):
        acc += sq[q]
    return acc


@njit(parallel=True, cache=True, fastmath=False)
def residual_restrict_par(x, m, b, bc, const, inv_s2, c6, rc):
    """Fused residual ``b - A x`` + 8-child mean into the coarse (natural layout) ``rc``.

    Returns:
        Squared 2-norm of the fine residual over the free cells.
    """
    acc = 0.0
    for ci in prange(1, rc.shape[0] - 1):
        acc += _restrict_plane(x, m, b, bc, const, inv_s2, c6, rc, ci)
    return acc


@njit(cache=True, fastmath=False)
def residual_restrict_ser(x, m, b, bc, const, inv_s2, c6, rc):
    """Serial twin of :func:`residual_restrict_par`."""
    acc = 0.0
    for ci in range(1, rc.shape[0] - 1):
        acc += _restrict_plane(x, m, b, bc, const, inv_s2, c6, rc, ci)
    return acc


@njit(parallel=True, cache=True, fastmath=False)
def restrict_constant(m, bc, rc):
    """8-child mean of a constant right-hand side ``bc`` on the free fine cells into ``rc``.

    What :func:`residual_restrict_par` computes for ``x = 0`` (up to the order of the float64
    sum), from the mask alone: the first step of a full-multigrid start, which thus needs
    neither a zeroed ``x`` nor a read of it.
    """
    nf0 = m.shape[1] - 2
    nf1 = m.shape[2] - 2
    nh = m.shape[3] - 1
    for ci in prange(1, rc.shape[0] - 1):
        for cj in range(1, rc.shape[1] - 1):
            for q in range(nh):
                rc[ci, cj, q + 1] = 0.0
            for i in range(2 * ci - 1, min(2 * ci, nf0) + 1):
                for j in range(2 * cj - 1, min(2 * cj, nf1) + 1):
                    for q in range(nh):
                        rc[ci, cj, q + 1] += 0.125 * bc * (m[0, i, j, q] + m[1, i, j, q + 1])


@njit(cache=True, fastmath=False)
def residual_norm2(x, m, b, bc, const, inv_s2, c6):
    """Squared 2-norm of ``b - A x`` over the free cells (single-level grids: tiny, serial)."""
    nh = x.shape[3] - 1
    acc = 0.0
    for i in range(1, x.shape[1] - 1):
        pair = np.empty(nh)
        sq = np.zeros(nh)
        for j in range(1, x.shape[2] - 1):
            _accumulate_rows(x, m, b, bc, const, inv_s2, c6, i, j, pair, sq)
        for q in range(nh):
            acc += sq[q]
    return acc


@njit(inline="always", fastmath=False)
def _prolong_plane(x, m, ec, i, assign):
    # Cell-centred trilinear weights 3/4, 1/4 per axis, as in ``_stencil``: E[q] (k = 2q) is the
    # lower child of coarse padded q + 1 (far parent q); O[p] (k = 2p - 1) the upper child of p.
    # The weights and the blended row are in x's type: a float32 level interpolates in
    # float32 (8 SIMD lanes; float64 literals would promote every product to 4 lanes).
    ci = (i + 1) // 2
    ni = ci - 1 if (i & 1) else ci + 1
    nc2 = ec.shape[2]
    nh = x.shape[3] - 1
    row = np.empty(nc2, dtype=x.dtype)
    w3 = x.dtype.type(0.75)
    w1 = x.dtype.type(0.25)
    for j in range(1, x.shape[2] - 1):
        cj = (j + 1) // 2
        nj = cj - 1 if (j & 1) else cj + 1
        for q in range(nc2):
            row[q] = w3 * (w3 * ec[ci, cj, q] + w1 * ec[ci, nj, q]) + w1 * (
                w3 * ec[ni, cj, q] + w1 * ec[ni, nj, q]
            )
        if assign:  # x = P ec: a correction solve's first step from e = 0, no zeroing pass
            for q in range(nh):
                x[0, i, j, q] = m[0, i, j, q] * (w3 * row[q + 1] + w1 * row[q])
            for p in range(1, nh + 1):
                x[1, i, j, p] = m[1, i, j, p] * (w3 * row[p] + w1 * row[p + 1])
            continue
        for q in range(nh):
            x[0, i, j, q] += m[0, i, j, q] * (w3 * row[q + 1] + w1 * row[q])
        for p in range(1, nh + 1):
            x[1, i, j, p] += m[1, i, j, p] * (w3 * row[p] + w1 * row[p + 1])


@njit(parallel=True, cache=True, fastmath=False)
def prolong_add_par(x, m, ec, assign):
    """``x += P ec`` (``assign``: ``x = P ec``) on free fine cells (trilinear, cell-centred;
    ``ec`` natural layout); blocked and ghost entries are left at / set to 0."""
    for i in prange(1, x.shape[1] - 1):
        _prolong_plane(x, m, ec, i, assign)


@njit(cache=True, fastmath=False)
def prolong_add_ser(x, m, ec, assign):
    """Serial twin of :func:`prolong_add_par`."""
    for i in range(1, x.shape[1] - 1):
        _prolong_plane(x, m, ec, i, assign)


@njit(inline="always", fastmath=False)
def _store_row(h, x, i, j):
    # Interleave the even/odd halves of split row (i, j) into natural row (i - 1, j - 1):
    # pairs first, then the odd-length tail, so that the loop has no branch (vectorizes).
    n2 = h.shape[2]
    half = n2 // 2
    for q in range(half):
        h[i - 1, j - 1, 2 * q] = x[0, i, j, q]
        h[i - 1, j - 1, 2 * q + 1] = x[1, i, j, q + 1]
    if n2 & 1:
        h[i - 1, j - 1, n2 - 1] = x[0, i, j, half]


@njit(parallel=True, cache=True, fastmath=False)
def residual_store_par(x, m, bc, inv_s2, c6, h):
    """Squared residual norm (constant rhs ``bc``, as :func:`residual_restrict_par` computes
    it) fused with the copy of ``x`` into ``h`` (n0, n1, n2), natural layout.

    One pass instead of a restriction plus :func:`._split_io.store`, for a final test whose
    restriction nobody uses.
    """
    nh = x.shape[3] - 1
    acc = 0.0
    for i in prange(1, x.shape[1] - 1):
        pair = np.zeros(nh)
        sq = np.zeros(nh)
        for j in range(1, x.shape[2] - 1):
            _accumulate_rows(x, m, x, bc, True, inv_s2, c6, i, j, pair, sq)
            _store_row(h, x, i, j)
        for q in range(nh):
            acc += sq[q]
    return acc
