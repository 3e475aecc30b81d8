"""Local gradient and Hessian bounds of a spline PSF around each sample, for the margin.

The sampled-data margin needs M_h (a Lipschitz constant of ∇h) and L_h (a bound on |∇h|)
only on the points a sample can reach in one hold period, i.e. the box of half-width ρ_i
around it. The global bounds of :class:`~psf_gym.field.SafetyFunction` are maxima over the
whole grid and are dominated by the steepest cells (the buffered obstacles' rims), often
ten times the local values where a sample actually is.

The field is the tensor-product quadratic B-spline with the cell samples as coefficients
(see :mod:`psf_gym.field`). At a point with rounded continuous index m (per axis), ∂_a h is
a convex combination of first differences along a of the cells m−1..m+1, ∂_aa h of second
differences centred on those cells and ∂_ab h of mixed differences of them (all weights
nonnegative and summing to one, per the derivation in ``SafetyFunction.hessian_bound``).
Over the box, m ranges over ``floor(u ± ρ/s + 0.5)``, so the maxima of those differences
over the index range widened by one cell per side bound the derivatives everywhere in it;
cells outside the grid count as 0, exactly as the field treats them.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, fastmath=False)
def _cell(h, i, j, k):
    nx, ny, nz = h.shape
    if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
        return h[i, j, k]
    return 0.0


@nb.njit(cache=True, fastmath=False)
def _local_one(h, lo, hi):
    # lo/hi: inclusive cell index ranges (3,) the footprints of the box can touch.
    d1 = np.zeros(3)
    d2 = np.zeros(3)
    mx = np.zeros(3)
    for i in range(lo[0], hi[0] + 1):
        for j in range(lo[1], hi[1] + 1):
            for k in range(lo[2], hi[2] + 1):
                c = _cell(h, i, j, k)
                px, py, pz = _cell(h, i + 1, j, k), _cell(h, i, j + 1, k), _cell(h, i, j, k + 1)
                mxm, mym, mzm = _cell(h, i - 1, j, k), _cell(h, i, j - 1, k), _cell(h, i, j, k - 1)
                d1[0] = max(d1[0], abs(px - c), abs(c - mxm))
                d1[1] = max(d1[1], abs(py - c), abs(c - mym))
                d1[2] = max(d1[2], abs(pz - c), abs(c - mzm))
                d2[0] = max(d2[0], abs(px - 2.0 * c + mxm))
                d2[1] = max(d2[1], abs(py - 2.0 * c + mym))
                d2[2] = max(d2[2], abs(pz - 2.0 * c + mzm))
                # mixed differences of the 2x2 blocks with (i, j, k) as lower or upper corner
                for si in (-1, 1):
                    for sj in (-1, 1):
                        a = _cell(h, i + si, j + sj, k) - _cell(h, i + si, j, k) \
                            - _cell(h, i, j + sj, k) + c
                        mx[0] = max(mx[0], abs(a))
                        b = _cell(h, i + si, j, k + sj) - _cell(h, i + si, j, k) \
                            - _cell(h, i, j, k + sj) + c
                        mx[1] = max(mx[1], abs(b))
                        e = _cell(h, i, j + si, k + sj) - _cell(h, i, j + si, k) \
                            - _cell(h, i, j, k + sj) + c
                        mx[2] = max(mx[2], abs(e))
    g = math.sqrt(d1[0] ** 2 + d1[1] ** 2 + d1[2] ** 2)
    m = math.sqrt(d2[0] ** 2 + d2[1] ** 2 + d2[2] ** 2 + 2.0 * (mx[0] ** 2 + mx[1] ** 2
                                                                  + mx[2] ** 2))
    return g, m


@nb.njit(cache=True, fastmath=False)
def _local_all(h, lower, inv, points, radius, grad_out, hess_out):
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    nmax = np.array(h.shape, dtype=np.float64)
    for n in range(points.shape[0]):
        r = radius[n] * inv
        for a in range(3):
            u = (points[n, a] - lower[a]) * inv - 0.5
            # beyond two cells outside the grid every coefficient is 0: clip to keep it small
            ulo = min(max(u - r, -3.0), nmax[a] + 2.0)
            uhi = min(max(u + r, -3.0), nmax[a] + 2.0)
            lo[a] = math.floor(ulo + 0.5) - 1
            hi[a] = math.floor(uhi + 0.5) + 1
        g, m = _local_one(h, lo, hi)
        grad_out[n] = g * inv
        hess_out[n] = m * inv * inv


#: Largest box [cells] scanned for a local bound; larger boxes use the global bounds.
MAX_LOCAL_CELLS = 5**3


def supports_local_bounds(psf) -> bool:
    """Whether ``psf`` exposes the spline coefficients (``h`` (nx,ny,nz)) and its ``grid``."""
    grid = getattr(psf, "grid", None)
    h = getattr(psf, "h", None)
    return (isinstance(h, np.ndarray) and h.ndim == 3 and hasattr(grid, "lower")
            and hasattr(grid, "spacing"))


def local_field_bounds(psf, points: np.ndarray, radius: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on |∇h| and on the Hessian's spectral norm over boxes around points.

    Args:
        psf: :class:`~psf_gym.field.SafetyFunction` (``h`` coefficients and ``grid``).
        points: (N, 3) box centres [m].
        radius: (N,) box half-widths ρ (per axis, so also Euclidean balls of radius ρ) [m].

    Returns:
        (gradient_bound (N,) [h/m], hessian_bound (N,) [h/m²]); each is at most the field's
        global bound and valid for every point within ρ_i of points[i] on every axis.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    rad = np.ascontiguousarray(radius, dtype=np.float64)
    grad, hess = np.empty(pts.shape[0]), np.empty(pts.shape[0])
    grid = psf.grid
    # A box of more than MAX_LOCAL_CELLS cells costs more to scan than it saves: there the
    # field's global bounds (cached per solve, and never below the local ones) are used.
    cells = (2.0 * rad / float(grid.spacing) + 3.0) ** 3
    big = cells > MAX_LOCAL_CELLS
    small = ~big
    if big.any():
        grad[big] = psf.gradient_bound()
        hess[big] = psf.hessian_bound()
    if small.any():
        g, m = np.empty(int(small.sum())), np.empty(int(small.sum()))
        _local_all(np.ascontiguousarray(psf.h, dtype=np.float64),
                   np.ascontiguousarray(grid.lower, dtype=np.float64),
                   1.0 / float(grid.spacing), np.ascontiguousarray(pts[small]),
                   np.ascontiguousarray(rad[small]), g, m)
        grad[small], hess[small] = g, m
    return grad, hess
